# @package _global_
# Train phase_rl's estimator (model/lstm.yaml: streaming LSTM on adaptive features) on the
# synthetic protocol extended to 84 training participants (data/synthetic_large.yaml; test
# is still groups 4-6), then evaluate it online. The shipped checkpoint
# (phase_rl/checkpoints/estimator.pt) is a 10-epoch run of this experiment (commit 0dadbd3,
# 2026-12-14), trained with the envelope-midrange centre hand-over of that commit (since
# replaced by the whole-cycle mean) and served with today's (docs/decisions/ records 020, 022), then fine-tuned on
# 180 participants by +experiment=estimator_finetune (docs/decisions/ records 025). A 20-epoch run
# (trainer.supervised.epochs=20) fits the synthetic people better and a real recording worse,
# and is not shipped (docs/decisions/ records 023). Run today, this experiment gives validation 0.0640 and
# test 0.0730 (its shipped run: 0.0651 / 0.0706). Training on the starts of streams
# (trainer.supervised.stream_start_share / stream_start_copies) and with a burn-in
# (trainer.supervised.burn_in) was measured and not adopted (docs/decisions/ records 024, 032); the options
# were removed after commit 3eb1a25.
name: estimator
stages: [estimator, estimator_eval]
defaults:
  - override /data: synthetic_large
trainer:
  supervised:
    epochs: 10  # 6 before commit 0dadbd3: validation 0.0768 -> 0.0651, test 0.0739 -> 0.0706 with 10
    # 32 sequences of 8 s (800 samples) per step: the LSTM learns from more than a cycle of
    # context, as it runs online (docs/decisions/ records 016); as many samples per step as 256 x 1 s
    batch_size: 32
    windows_per_epoch: 32000
    lr: 0.002
    lr_schedule: cosine
    calibration: mixed
    buffer_samples: [3, 10, 20, 50, 100, 200, 300]  # 3: the paper's closed loop
    sequence_length: 800
