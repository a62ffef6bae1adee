# The bench study again, every pair from one pretrained start (docs/study.md, "The study's
# verdicts"). Written on 2026-12-24 after the pre-registered study had flown 21 of its 30
# runs, because its design was found not to pair what it meant to: the calibration's six
# baselines on worlds 21 and 22 (dense by frontier, random at α 1000 and 100), which the
# pre-registration took over as the study's own, flew before the pretraining cache was
# rebuilt, so they start from another model than every other run (mission 0 8.8 against
# 8.4 %). This file re-flies those six from the study's start (results/bench/start/) and takes
# every other run from results/bench (copied, not flown again), with the same grid, worlds,
# claims and rule. It is a disclosed deviation, not a second chance: results/bench's
# verdicts are the pre-registered ones and stay reported first. Flown after results/bench,
# niced, in the background:
#   cp -n results/bench/start/*.ckpt ~/.cache/ipp-ground-station/
#   for d in results/bench/runs/*/; do    # every finished run but the six baselines
#     [ -f $d/done.json ] || continue
#     case $(basename $d) in dense+none--frontier--a1000--w2[12]-*|random+none--*--w2[12]-*) continue;; esac
#     mkdir -p results/bench-same-start/runs/$(basename $d); cp -n $d/done.json $_/
#   done
#   nice -n 10 .venv/bin/ipp study studies/bench-same-start.yaml
name: bench-same-start
output_dir: results/bench-same-start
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
