# Calibration of the benchmark world (issue: a world where labels bind) with the paper's
# baselines only: dense labels flown by frontier, and random human pixels at α = 1000 and at
# α = 100 (the proxy finds the bench world binds labels at a tenth of the paper's budget:
# docs/study.md). No targeted or pseudo-label configuration flies on the bench world before
# its freeze commit. 3 configurations x 2 worlds = 6 ten-mission campaigns. (Dense labels
# flown by coverage calibrate no target: studies/bench.yaml flies them for claim 3.)
# Resumable: run it again after an interruption; niced and in the background:
#   nice -n 10 .venv/bin/ipp study studies/bench-calibration.yaml
name: bench-calibration
profile: bench
world_seeds: [21, 22]
repeats: 1
output_dir: results/bench-calibration
table_missions: [3, 6, 9, 10]
grids:
  - name: "dense labels (Table I's upper bound)"
    human_strategy: [dense]
    pseudo_strategy: [none]
    planner: [frontier]
    alpha_per_400: [1000]
  - name: "random sparse human pixels (Table I's Random)"
    human_strategy: [random]
    pseudo_strategy: [none]
    planner: [frontier]
    alpha_per_400: [1000, 100]
