# Issue 25's quality check: the training-speed changes (channels-last ERFNet, fused AdamW,
# the warm job process) must not move the quick study's results. Dense labels and the full
# method on worlds 7 and 8, 3 repeats each (a repeat reseeds the label draws and the
# re-training), flown by the code before the changes and after, back to back on one machine.
# The table in benchmarks/README.md compares the final mIoU's mean ± sd.
name: training-quality
profile: quick
missions: 3
world_seeds: [7, 8]
repeats: 3
keep_data: false
grids:
  - name: "dense labels"
    human_strategy: [dense]
    pseudo_strategy: [none]
    planner: [frontier]
    alpha_per_400: [1000]
  - name: "the full method"
    human_strategy: [impurity_random]
    pseudo_strategy: [uncertainty_random]
    planner: [frontier]
    alpha_per_400: [1000]
