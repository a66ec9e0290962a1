# @package _global_
# Where the estimator's error comes from: the synthetic protocol regenerated with one nuisance
# removed at a time (noise, centre drift, period jitter, tempo drift, gaps), scored online.
#   python -m phase_rl.train +experiment=error_budget [trainer.evaluation.checkpoint=PATH]
name: error_budget
stages: [error_budget]
