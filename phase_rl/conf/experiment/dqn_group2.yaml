# @package _global_
# Train the DQN agent of group 2 and evaluate it against the baselines (true phases).
# The shipped phase_rl/checkpoints/dqn_group2.pt is this run (from the repository root):
#   python -m phase_rl.train +experiment=dqn_group2 trainer.dqn.checkpoint=phase_rl/checkpoints/dqn_group2.pt
# (without that override the agent stays in the run directory: nothing shipped is overwritten)
# seed 3, phase_noise 0.1: of 12 agents (training seeds 0-3 x trainer.dqn.phase_noise 0, 0.05, 0.1 rad),
# the one with the highest <r> with estimated phases on the closed loop's validation seeds (docs/decisions/ records 038)
name: dqn_group2
seed: 3
stages: [dqn, dqn_eval]
defaults:
  - override /env: group2
trainer:
  dqn:
    total_frames: 2880000  # 288k decisions = 960 episodes of 30 s
    phase_noise: 0.1
  dqn_eval:
    groups: [group2]
