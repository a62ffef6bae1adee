# Calibration of the benchmark world (issue: a world where labels bind) with the paper's
# baselines only: dense labels flown by frontier and by coverage, and random human pixels at
# α = 1000 and at α = 100 (the proxy finds the bench world binds labels at a tenth of the
# paper's budget: docs/study.md). No targeted or pseudo-label configuration flies on the
# bench world before its freeze commit. 4 configurations x 2 worlds = 8 ten-mission campaigns.
# Resumable: run it again after an interruption; niced and in the background:
#   nice -n 10 .venv/bin/ipp study studies/bench-calibration.yaml
name: bench-calibration
profile: bench
world_seeds: [21, 22]
repeats: 1
output_dir: results/bench-calibration
grids:
  - name: "dense labels by each planner (Table I's upper bound)"
    human_strategy: [dense]
    pseudo_strategy: [none]
    planner: [frontier, coverage]
    alpha_per_400: [1000]
  - name: "random sparse human pixels (Table I's Random)"
    human_strategy: [random]
    pseudo_strategy: [none]
    planner: [frontier]
    alpha_per_400: [1000, 100]
