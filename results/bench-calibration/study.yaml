name: bench-calibration
profile: bench
overrides: {}
missions: null
world_seeds:
- 21
- 22
repeats: 1
grids:
- name: dense labels (Table I's upper bound)
  human_strategy:
  - dense
  pseudo_strategy:
  - none
  planner:
  - frontier
  alpha_per_400:
  - 1000
  fields: {}
- name: random sparse human pixels (Table I's Random)
  human_strategy:
  - random
  pseudo_strategy:
  - none
  planner:
  - frontier
  alpha_per_400:
  - 1000
  - 100
  fields: {}
output_dir: results/bench-calibration
table_missions:
- 3
- 6
- 9
- 10
keep_data: false
claims: []
