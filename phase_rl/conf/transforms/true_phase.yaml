# The agent sees the true phases of the simulation.
name: true_phase
chain:
  - _target_: phase_rl.factories.sync_observation
    phase_key: phase
