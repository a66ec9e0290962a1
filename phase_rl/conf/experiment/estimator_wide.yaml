# @package _global_
# Fine-tune an estimator on wider motions (issue 29, item 4): the recipe of
# +experiment=estimator_finetune (from trainer.supervised.init_checkpoint, default the shipped
# estimator: 3 epochs of the chord loss at a quarter of +experiment=estimator's learning rate,
# cosine schedule, whole-trajectory and buffer calibration mixed) on data=synthetic_wide
# (20-450 mm peak to peak, 0.2-1.5 Hz, holds at the turning points, stops, changes of tempo,
# diagonal axes; 180 training participants, seed 20261230). Then the online evaluation and the
# error by condition of the new estimator beside the shipped one, with the paired difference
# (stage condition_budget, on the validation split of data=synthetic_wide and the ood set):
#   python -m phase_rl.train +experiment=estimator_wide [trainer.supervised.init_checkpoint=PATH]
name: estimator_wide
stages: [estimator, estimator_eval, condition_budget]
defaults:
  - override /data: synthetic_wide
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
