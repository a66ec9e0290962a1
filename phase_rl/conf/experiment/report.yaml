# @package _global_
# The report of docs/results.md: every measurement of docs/protocol.md, by one command.
#   python -m phase_rl.train +experiment=report [trainer.report.parts=[tuning,estimators]] [trainer.report.dir=DIR]
# The frozen checkpoints: the shipped estimator and agents, and under phase_rl/checkpoints/agents
# the agents of the spread and of the regime table (trained with +experiment=dqn_groupN, the
# commands in docs/results.md). val: the validation split of data=synthetic_large.
defaults:
  - override /data: synthetic_large
name: report
stages: [report]
trainer:
  report:
    closed_loop:
      spread_agents:
        group1: [agents/group1_ring_seed11.pt, agents/group1_ring_seed12.pt]
        group2: [agents/group2_ring_seed11.pt, agents/group2_ring_seed12.pt]
    regimes:
      regimes:
        ring:
          adjacency: ring
          divisor: 7
          agents: {group1: dqn_group1.pt, group2: dqn_group2.pt}
        complete_k7:
          adjacency: complete
          divisor: 7
          agents: {group1: agents/group1_complete_k7.pt, group2: agents/group2_complete_k7.pt}
        complete_k56:
          adjacency: complete
          divisor: 56
          agents: {group1: agents/group1_complete_k56.pt, group2: agents/group2_complete_k56.pt}
