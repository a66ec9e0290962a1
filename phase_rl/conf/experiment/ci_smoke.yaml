# @package _global_
# The whole pipeline end to end on tiny settings (about a minute on 2 cores): train and
# evaluate an estimator, train and evaluate a DQN agent, run the closed loop with both.
name: ci_smoke
stages: [estimator, estimator_eval, dqn, dqn_eval, closed_loop]
defaults:
  - override /data: tiny
trainer:
  supervised:
    epochs: 1
    batch_size: 64
    windows_per_epoch: 2000
    sequence_length: 30
    validation_windows: 512
  evaluation:
    buffer_samples: [20, 200]
    baselines: [phase_portrait, afo]
  dqn:
    total_frames: 6400
    frames_per_batch: 1600
    num_envs: 16
    init_random_frames: 1600
    annealing_frames: 3200
    eval_every_frames: 0
  dqn_eval:
    groups: [group1]
    trials: 2
    duration_s: 3.0
