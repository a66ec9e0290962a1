# @package _global_
# Train phase_rl's estimator on the default synthetic dataset, then evaluate it online.
# Reproduces the shipped checkpoint (phase_rl/checkpoints/estimator.pt) with
#   python -m phase_rl.train +experiment=estimator trainer.supervised.checkpoint=phase_rl/checkpoints/estimator.pt
name: estimator
stages: [estimator, estimator_eval]
trainer:
  supervised:
    epochs: 10
    batch_size: 256
    lr: 0.002
    calibration: mixed
