# @package _global_
# Fine-tune an estimator on the synthetic protocol extended to 180 training participants
# (data/synthetic_xl.yaml; test is still groups 4-6), then evaluate it online: the weights
# and the normaliser of trainer.supervised.init_checkpoint (default: the shipped one) are
# trained on for 3 epochs at a quarter of the learning rate of +experiment=estimator, with
# the chord loss (docs/decisions.md, "The chord loss").
# The shipped checkpoint (phase_rl/checkpoints/estimator.pt) is four rounds of this
# experiment (three run in the tenth session, one in the eleventh), each on the one before,
# from the checkpoint shipped before them (commit f2f9253, itself this experiment with the
# MSE run in the eighth session on commit a101556's; docs/decisions.md, "More participants"
# and "The chord loss"); since the thirteenth session its weights are served with
# model.features.half_cycle_centre=true, since the fourteenth also with
# model.features.harmonic_centre=true, which they were trained without. To reproduce them
# (the rounds ran before the options existed, hence their =false):
#   mkdir -p round0/checkpoints
#   git show f2f9253:phase_rl/checkpoints/estimator.pt > round0/checkpoints/estimator.pt
#   for k in 1 2 3 4; do python -m phase_rl.train +experiment=estimator_finetune threads=1 \
#       hydra.run.dir=round$k trainer.supervised.init_checkpoint=round$((k-1))/checkpoints/estimator.pt \
#       model.features.half_cycle_centre=false model.features.harmonic_centre=false; done
name: estimator_finetune
stages: [estimator, estimator_eval]
defaults:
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
