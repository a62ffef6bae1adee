# The smallest study: the paper's method on two tiny worlds, two missions each (seconds to
# a minute a run). tests/mission_sim/test_study_end_to_end.py runs it against a real service.
name: tiny
profile: tiny
missions: 2
world_seeds: [3, 4]
grids:
  - name: method
    human_strategy: [impurity_random]
    pseudo_strategy: [uncertainty_random]
    planner: [frontier]
