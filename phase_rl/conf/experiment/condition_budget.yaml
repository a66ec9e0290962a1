# @package _global_
# The estimator's error by motion condition (issue 29, item 4): amplitude, frequency, dwell at
# the turning points, stops, changes of tempo, diagonal axes, hesitations and the plain case, on
# the validation split of data=synthetic_wide and on the out-of-family test set, online after a
# calibration buffer of 200 samples (phase_rl/evaluation/condition_budget.py).
#   python -m phase_rl.train +experiment=condition_budget                      # the shipped estimator
#   python -m phase_rl.train +experiment=condition_budget condition_budget.checkpoints=[shipped,PATH]
# With two checkpoints the table gives the second's paired difference from the first per condition.
name: condition_budget
stages: [condition_budget]
defaults:
  - override /data: synthetic_wide
