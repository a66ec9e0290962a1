# @package _global_
# Evaluate an estimator checkpoint online (default: the shipped one) without training:
#   python -m phase_rl.train +experiment=estimator_eval [trainer.evaluation.checkpoint=PATH]
name: estimator_eval
stages: [estimator_eval]
