name: quick
profile: quick
overrides: {}
missions: 3
world_seeds:
- 7
- 8
repeats: 1
grids:
- name: 'claim 1: targeted sparse human labels vs random and dense (Fig. 3, Table
    I)'
  human_strategy:
  - dense
  - random
  - impurity_random
  pseudo_strategy:
  - none
  planner:
  - frontier
  alpha_per_400:
  - 1000
  fields: {}
- name: "claim 1 at a smaller budget: the gain over random grows as \u03B1 shrinks\
    \ (Fig. 5)"
  human_strategy:
  - random
  - impurity_random
  pseudo_strategy:
  - none
  planner:
  - frontier
  alpha_per_400:
  - 100
  fields: {}
- name: 'claim 2: map pseudo labels vs Random, Dist-Align and human only (Fig. 6)'
  human_strategy:
  - impurity_random
  pseudo_strategy:
  - none
  - uncertainty_random
  - random
  - dist_align
  planner:
  - frontier
  alpha_per_400:
  - 1000
  fields: {}
- name: 'the loss: Eq. 3 vs the reference''s joint mean'
  human_strategy:
  - impurity_random
  pseudo_strategy:
  - uncertainty_random
  planner:
  - frontier
  alpha_per_400:
  - 1000
  fields:
    loss:
    - eq3
    - joint
- name: 'claim 3: frontier vs coverage for the full method'
  human_strategy:
  - impurity_random
  pseudo_strategy:
  - uncertainty_random
  planner:
  - frontier
  - coverage
  alpha_per_400:
  - 1000
  fields: {}
output_dir: null
table_missions: null
keep_data: false
