# @package _global_
# The virtual agent joins recorded groups (docs/agent.md): every policy (the shipped DQN of
# trainer.agent_replay.agent and the fixed, kuramoto and phase-locking baselines) joins each
# coupled group of the synthetic protocol's test groups 4-6 (6 trials each) from its start,
# with 7 participants per group: the group size the shipped agents were trained for (M = 8).
# The replayed participants do not react to the agent: this measures how well it follows a group.
# trainer.agent_replay.source=FOLDER replays recordings instead (one group per file).
name: agent_replay
stages: [agent_replay]
data:
  synthetic:
    participants: 7
    conditions: [coupled]
