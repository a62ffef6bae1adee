name: bench-same-start
profile: bench
overrides: {}
missions: null
world_seeds:
- 21
- 22
- 23
repeats: 1
grids:
- name: "claim 1: targeted vs random human pixels, and dense (Table I), \u03B1 = 1000"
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
- name: "claim 1 at \u03B1 = 100, where the bench world binds labels as Potsdam at\
    \ \u03B1 = 1000"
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
- name: 'claim 2: map pseudo labels vs human only and Dist-Align (Fig. 6)'
  human_strategy:
  - impurity_random
  pseudo_strategy:
  - none
  - uncertainty_random
  - dist_align
  planner:
  - frontier
  alpha_per_400:
  - 1000
  - 100
  fields: {}
- name: 'claim 3: dense labels, frontier vs coverage (Fig. 3)'
  human_strategy:
  - dense
  pseudo_strategy:
  - none
  planner:
  - frontier
  - coverage
  alpha_per_400:
  - 1000
  fields: {}
output_dir: results/bench-same-start
table_missions:
- 3
- 6
- 9
- 10
keep_data: false
claims:
- name: "1 (primary, \u03B1 100): impurity beats random human pixels"
  better:
    human_strategy: impurity_random
    pseudo_strategy: none
    alpha_per_400: 100
  than:
    human_strategy: random
    pseudo_strategy: none
    alpha_per_400: 100
  min_gain: 2.0
  mission: null
- name: "1 (\u03B1 1000): impurity beats random human pixels"
  better:
    human_strategy: impurity_random
    pseudo_strategy: none
    alpha_per_400: 1000
  than:
    human_strategy: random
    pseudo_strategy: none
    alpha_per_400: 1000
  min_gain: 2.0
  mission: null
- name: "2 (primary, \u03B1 100): map pseudo labels beat human labels alone"
  better:
    pseudo_strategy: uncertainty_random
    alpha_per_400: 100
  than:
    human_strategy: impurity_random
    pseudo_strategy: none
    alpha_per_400: 100
  min_gain: 1.0
  mission: null
- name: "2 (primary, \u03B1 100): map pseudo labels beat Dist-Align's"
  better:
    pseudo_strategy: uncertainty_random
    alpha_per_400: 100
  than:
    pseudo_strategy: dist_align
    alpha_per_400: 100
  min_gain: 1.0
  mission: null
- name: "2 (\u03B1 1000): map pseudo labels beat human labels alone"
  better:
    pseudo_strategy: uncertainty_random
    alpha_per_400: 1000
  than:
    human_strategy: impurity_random
    pseudo_strategy: none
    alpha_per_400: 1000
  min_gain: 1.0
  mission: null
- name: "2 (\u03B1 1000): map pseudo labels beat Dist-Align's"
  better:
    pseudo_strategy: uncertainty_random
    alpha_per_400: 1000
  than:
    pseudo_strategy: dist_align
    alpha_per_400: 1000
  min_gain: 1.0
  mission: null
- name: '3: frontier beats coverage (dense labels)'
  better:
    human_strategy: dense
    planner: frontier
  than:
    human_strategy: dense
    planner: coverage
  min_gain: 1.0
  mission: null
