# @package _global_
# Fine-tune an estimator on the synthetic protocol extended to 180 training participants
# (data/synthetic_xl.yaml; test is still groups 4-6), then evaluate it online: the weights
# and the normaliser of trainer.supervised.init_checkpoint (default: the shipped one) are
# trained on for 3 epochs at a quarter of the learning rate of +experiment=estimator.
# The shipped checkpoint (phase_rl/checkpoints/estimator.pt) is this experiment run in the
# eighth session on the checkpoint shipped before it (commit a101556; docs/decisions.md,
# "More participants: fine-tuned on 180"). To reproduce it:
#   git show a101556:phase_rl/checkpoints/estimator.pt > parent.pt
#   python -m phase_rl.train +experiment=estimator_finetune threads=1 \
#       trainer.supervised.init_checkpoint=parent.pt
name: estimator_finetune
stages: [estimator, estimator_eval]
defaults:
  - override /data: synthetic_xl
trainer:
  supervised:
    init_checkpoint: shipped
    epochs: 3
    batch_size: 32
    windows_per_epoch: 32000
    lr: 0.0005
    lr_schedule: cosine
    calibration: mixed
    buffer_samples: [3, 10, 20, 50, 100, 200, 300]
    sequence_length: 800
