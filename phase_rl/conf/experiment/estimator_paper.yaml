# @package _global_
# The paper's configuration exactly: raw calibrated position + velocity, min-max
# normalisation, whole-trajectory calibration, 10 epochs, batch 32, Adam 1e-3.
name: estimator_paper
stages: [estimator, estimator_eval]
defaults:
  - override /model: paper
trainer:
  supervised:
    epochs: 10
    batch_size: 32
    lr: 0.001
    calibration: trajectory
