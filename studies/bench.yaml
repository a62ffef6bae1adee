# The pre-registered study on the frozen benchmark world (docs/study.md, "The benchmark
# study"). Its grid, worlds and claims with their rule are written down before any targeted
# or pseudo-label configuration flew on the bench world, and it is not flown before the
# world's freeze commit (docs/study.md names it; until then the world is a draft). 10 configurations x 3 worlds = 30
# ten-mission campaigns; the baselines' runs on worlds 21 and 22 are the calibration's
# (results/bench-calibration/, the same profile and code: their done.json are copied into
# results/bench/runs/, and the study keeps them as finished). World 23 was never looked at.
# Resumable; niced and in the background, in shards if there are several machines:
#   nice -n 10 .venv/bin/ipp study studies/bench.yaml [--shard K/N]
#   .venv/bin/ipp study studies/bench.yaml --summary-only
name: bench
profile: bench
world_seeds: [21, 22, 23]
repeats: 1
table_missions: [3, 6, 9, 10]
grids:
  - name: "claim 1: targeted vs random human pixels, and dense (Table I), α = 1000"
    human_strategy: [dense, random, impurity_random]
    pseudo_strategy: [none]
    planner: [frontier]
    alpha_per_400: [1000]
  - name: "claim 1 at α = 100, where the bench world binds labels as Potsdam at α = 1000"
    human_strategy: [random, impurity_random]
    pseudo_strategy: [none]
    planner: [frontier]
    alpha_per_400: [100]
  - name: "claim 2: map pseudo labels vs human only and Dist-Align (Fig. 6)"
    human_strategy: [impurity_random]
    pseudo_strategy: [none, uncertainty_random, dist_align]
    planner: [frontier]
    alpha_per_400: [1000, 100]
  - name: "claim 3: dense labels, frontier vs coverage (Fig. 3)"
    human_strategy: [dense]
    pseudo_strategy: [none]
    planner: [frontier, coverage]
    alpha_per_400: [1000]
# Judged at the last mission (10) by mission_sim/study/claims.py: paired by world, 95 %
# Student-t interval over the 3 worlds; holds where better on every world and the interval
# is above 0, does not hold where it is below min_gain (points), else not shown. Claims 1
# and 2 are judged at α = 100 (primary) and reported at α = 1000 (the paper's figure).
claims:
  - name: "1 (primary, α 100): impurity beats random human pixels"
    better: {human_strategy: impurity_random, pseudo_strategy: none, alpha_per_400: 100}
    than: {human_strategy: random, pseudo_strategy: none, alpha_per_400: 100}
    min_gain: 2.0
  - name: "1 (α 1000): impurity beats random human pixels"
    better: {human_strategy: impurity_random, pseudo_strategy: none, alpha_per_400: 1000}
    than: {human_strategy: random, pseudo_strategy: none, alpha_per_400: 1000}
    min_gain: 2.0
  - name: "2 (primary, α 100): map pseudo labels beat human labels alone"
    better: {pseudo_strategy: uncertainty_random, alpha_per_400: 100}
    than: {human_strategy: impurity_random, pseudo_strategy: none, alpha_per_400: 100}
    min_gain: 1.0
  - name: "2 (primary, α 100): map pseudo labels beat Dist-Align's"
    better: {pseudo_strategy: uncertainty_random, alpha_per_400: 100}
    than: {pseudo_strategy: dist_align, alpha_per_400: 100}
    min_gain: 1.0
  - name: "2 (α 1000): map pseudo labels beat human labels alone"
    better: {pseudo_strategy: uncertainty_random, alpha_per_400: 1000}
    than: {human_strategy: impurity_random, pseudo_strategy: none, alpha_per_400: 1000}
    min_gain: 1.0
  - name: "2 (α 1000): map pseudo labels beat Dist-Align's"
    better: {pseudo_strategy: uncertainty_random, alpha_per_400: 1000}
    than: {pseudo_strategy: dist_align, alpha_per_400: 1000}
    min_gain: 1.0
  - name: "3: frontier beats coverage (dense labels)"
    better: {human_strategy: dense, planner: frontier}
    than: {human_strategy: dense, planner: coverage}
    min_gain: 1.0
