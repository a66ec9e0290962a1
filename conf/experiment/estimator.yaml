# @package _global_
# Train phase_rl's estimator (model/lstm.yaml: streaming LSTM on adaptive features) on the
# default synthetic dataset, then evaluate it online. The shipped checkpoint
# (phase_rl/checkpoints/estimator.pt) is this run:
#   python -m phase_rl.train +experiment=estimator trainer.supervised.checkpoint=phase_rl/checkpoints/estimator.pt
name: estimator
stages: [estimator, estimator_eval]
trainer:
  supervised:
    epochs: 6
    batch_size: 256
    windows_per_epoch: 256000
    lr: 0.002
    lr_schedule: cosine
    calibration: mixed
    sequence_length: 100
