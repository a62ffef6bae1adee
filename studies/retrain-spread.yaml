# The spread that matters for the quick study's figures: a campaign's final labels re-trained
# from the pretrained checkpoint with other training seeds (each re-training is a new job, and
# the job id seeds it). `benchmarks/retrain_spread.py` flies this study with its data kept,
# then re-trains each run's final labels through the service's REST API.
#
# The configuration is the quick study's human-only "ours" (impurity_random, no pseudo labels):
# with no pseudo labels, the re-trainings' data is exactly the campaign's last training data.
name: retrain-spread
profile: quick
missions: 3
world_seeds: [7, 8]
repeats: 1
keep_data: true
grids:
  - name: "ours, human labels only (the quick study's impurity_random + none)"
    human_strategy: [impurity_random]
    pseudo_strategy: [none]
    planner: [frontier]
    alpha_per_400: [1000]
