# @package _global_
# Fine-tune an estimator on the synthetic protocol extended to 180 training participants
# (data/synthetic_xl.yaml; test is still groups 4-6), then evaluate it online: the weights
# and the normaliser of trainer.supervised.init_checkpoint (default: the shipped one) are
# trained on for 3 epochs at a quarter of the learning rate of +experiment=estimator, with
# the chord loss (docs/decisions/030-chord-loss.md).
# The shipped checkpoint (phase_rl/checkpoints/estimator.pt) is four rounds of this
# experiment (rounds 1-3 shipped in commit 6a77555, round 4 in 107a4c5), each on the one
# before, from the checkpoint shipped before them (commit f2f9253, itself this experiment with
# the MSE, commit 50fa175, on commit a101556's; docs/decisions/ records 025 and 030, 031); since commit 48594a9
# (2026-12-18) its weights are served with
# model.features.half_cycle_centre=true, since commit 89bfe66 (2026-12-18) also with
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
