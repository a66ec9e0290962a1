# @package _global_
# Train phase_rl's estimator (model/lstm.yaml: streaming LSTM on adaptive features) on the
# synthetic protocol extended to 84 training participants (data/synthetic_large.yaml; test
# is still groups 4-6), then evaluate it online. The shipped checkpoint
# (phase_rl/checkpoints/estimator.pt) is this run:
#   python -m phase_rl.train +experiment=estimator trainer.supervised.checkpoint=phase_rl/checkpoints/estimator.pt
name: estimator
stages: [estimator, estimator_eval]
defaults:
  - override /data: synthetic_large
trainer:
  supervised:
    epochs: 5
    batch_size: 256
    windows_per_epoch: 256000
    lr: 0.002
    lr_schedule: cosine
    calibration: mixed
    sequence_length: 100
