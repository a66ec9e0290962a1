# @package _global_
# Evaluate the shipped agents (phase_rl/checkpoints/dqn_group{1,2}.pt) on both groups:
# 5 trials x 30 s on fixed seeds, against the baselines no_agent, fixed, kuramoto, phase_locking.
#   python -m phase_rl.train +experiment=dqn_eval
# Other agents: +trainer.dqn_eval.checkpoints.group1=path/to/agent.pt
name: dqn_eval
stages: [dqn_eval]
trainer:
  dqn_eval:
    groups: [group1, group2]
    trials: 5
    duration_s: 30.0
    seed: 1000
