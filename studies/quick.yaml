# The paper's three claims on the CPU profile (160 px images, lite ERFNet, 3 missions), each
# configuration on two synthetic worlds. 11 configurations x 2 worlds = 22 campaigns; the
# progress bar estimates the time left from the first runs. Resumable: run `ipp study
# studies/quick.yaml` again after an interruption and only what is unfinished is flown.
#
# α is given per 400² image (the paper's unit, profile field alpha_per_400) and scaled with
# the image area: 1000 -> 160 px per 160² image (0.6 %), 100 -> 16 px (0.06 %).
name: quick
profile: quick
missions: 3
world_seeds: [7, 8]
repeats: 1
# Each run keeps its database, checkpoints and world (about 160 MB a run), so that the
# pseudo labels and the re-training spread can be measured on the study's own runs
# (benchmarks/pseudo_label_accuracy.py, benchmarks/retrain_spread.py).
keep_data: true
grids:
  - name: "claim 1: targeted sparse human labels vs random and dense (Fig. 3, Table I)"
    human_strategy: [dense, random, impurity_random]
    pseudo_strategy: [none]
    planner: [frontier]
    alpha_per_400: [1000]
  - name: "claim 1 at a smaller budget: the gain over random grows as α shrinks (Fig. 5)"
    human_strategy: [random, impurity_random]
    pseudo_strategy: [none]
    planner: [frontier]
    alpha_per_400: [100]
  - name: "claim 2: map pseudo labels vs Random, Dist-Align and human only (Fig. 6)"
    human_strategy: [impurity_random]
    pseudo_strategy: [none, uncertainty_random, random, dist_align]
    planner: [frontier]
    alpha_per_400: [1000]
  # Eq. 3 as written (human mean + pseudo mean) vs the reference's single joint mean.
  - name: "the loss: Eq. 3 vs the reference's joint mean"
    human_strategy: [impurity_random]
    pseudo_strategy: [uncertainty_random]
    planner: [frontier]
    alpha_per_400: [1000]
    fields: {loss: [eq3, joint]}
  # The paper's own planner comparisons (Fig. 3 and 6): dense labels flown by each planner,
  # and the full method by frontier against dense by coverage.
  - name: "claim 3: dense labels, frontier vs coverage"
    human_strategy: [dense]
    pseudo_strategy: [none]
    planner: [frontier, coverage]
    alpha_per_400: [1000]
  - name: "claim 3: frontier vs coverage for the full method"
    human_strategy: [impurity_random]
    pseudo_strategy: [uncertainty_random]
    planner: [frontier, coverage]
    alpha_per_400: [1000]
