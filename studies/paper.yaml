# The paper's experiments (Sec. IV) on the paper profile (400² images at 0.15 m, full
# ERFNet, T = 50, 10 missions of 1800 s, β = 5 %), three runs each as in the paper, here on
# three synthetic worlds. For a GPU: 27 configurations x 3 worlds = 81 campaigns.
#
# α is per 400² image (profile field alpha_per_400), the paper's unit.
name: paper
profile: paper
world_seeds: [7, 8, 9]
repeats: 1
grids:
  - name: "human label selection at α 1000 (Fig. 3, Table I)"
    human_strategy: [impurity_random, uncertainty_random, random_uncertainty, random, impurity_top]
    pseudo_strategy: [none]
    planner: [frontier]
    alpha_per_400: [1000]
  - name: "dense labels: the upper bounds (Fig. 3 and 6)"
    human_strategy: [dense]
    pseudo_strategy: [none]
    planner: [frontier, coverage]
    alpha_per_400: [1000]
  - name: "human labelling budget, ours vs random (Fig. 5)"
    human_strategy: [impurity_random, random]
    pseudo_strategy: [none]
    planner: [frontier]
    alpha_per_400: [100, 500, 1000, 2000, 5000, 10000]
  - name: "pseudo label selection at α 1000 (Fig. 6)"
    human_strategy: [impurity_random]
    pseudo_strategy: [none, uncertainty_random, random, dist_align]
    planner: [frontier]
    alpha_per_400: [1000]
  - name: "human only vs with our pseudo labels over the budget (Fig. 7)"
    human_strategy: [impurity_random]
    pseudo_strategy: [none, uncertainty_random]
    planner: [frontier]
    alpha_per_400: [100, 500, 1000, 2000]
  - name: "frontier vs coverage for the full method"
    human_strategy: [impurity_random]
    pseudo_strategy: [uncertainty_random]
    planner: [frontier, coverage]
    alpha_per_400: [1000]
  # Eq. 3 as written (human mean + pseudo mean) vs the reference's single joint mean.
  - name: "the loss: Eq. 3 vs the reference's joint mean"
    human_strategy: [impurity_random]
    pseudo_strategy: [random, uncertainty_random, dist_align]
    planner: [frontier]
    alpha_per_400: [1000]
    fields: {loss: [eq3, joint]}
