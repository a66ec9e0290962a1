# @package _global_
# Error of the estimator (default: the shipped one) around marker gaps of 0.05-2 s planted
# in the test trajectories, with the calibration buffer of `estimate`:
#   python -m phase_rl.train +experiment=gap_eval [trainer.evaluation.checkpoint=PATH]
name: gap_eval
stages: [gap_eval]
