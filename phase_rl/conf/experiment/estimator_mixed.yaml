# @package _global_
# Fine-tune an estimator on the protocol's motions and the wider ones together (issue 29,
# item 4; docs/decisions/048-mixed-fine-tune-protocol.md): the recipe of
# +experiment=estimator_finetune (3 epochs of the chord loss at a quarter of
# +experiment=estimator's learning rate, cosine schedule, whole-trajectory and buffer
# calibration mixed) on the train splits of data=synthetic_xl and data=synthetic_wide joined
# (180 + 180 training participants; the best epoch by the loss on both val splits). Then the
# online evaluation and the error by condition beside the shipped estimator:
#   python -m phase_rl.train +experiment=estimator_mixed trainer.supervised.init_checkpoint=PATH
name: estimator_mixed
stages: [estimator, estimator_eval, condition_budget]
defaults:
  - /data@trainer.supervised.extra_data.wide: synthetic_wide
  - override /data: synthetic_xl
trainer:
  supervised:
    init_checkpoint: shipped
    epochs: 3
    loss: chord
    batch_size: 32
    windows_per_epoch: 32000
    lr: 0.0005
    lr_schedule: cosine
    calibration: mixed
    buffer_samples: [3, 10, 20, 50, 100, 200, 300]
    sequence_length: 800
condition_budget:
  checkpoints: [shipped, trained]
