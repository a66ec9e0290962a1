# A small synthetic dataset for smoke tests: 2 groups, 2 participants, 2 trials, 20 s.
source: synthetic
synthetic:
  groups: 2
  participants: 2
  trials: 2
  duration_s: [15.0, 20.0]
split:
  train_groups: [1]
  test_groups: [2]
  val_fraction: 0.5
