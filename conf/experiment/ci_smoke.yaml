# @package _global_
# The whole pipeline end to end on tiny settings (< 1 minute on 2 cores).
name: ci_smoke
stages: [estimator, estimator_eval]
defaults:
  - override /data: tiny
trainer:
  supervised:
    epochs: 1
    batch_size: 64
    windows_per_epoch: 2000
  evaluation:
    buffer_samples: [20, 200]
