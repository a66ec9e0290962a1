# As estimated_phase, but the agent's own phase is read from the env, as a virtual agent
# knows its own phase; only the others' phases are estimated 
# (docs/decisions/036-known-agent-phase.md).
name: estimated_phase_known_agent
chain:
  - _target_: phase_rl.factories.motion_synthesis
  - _target_: phase_rl.transforms.CalibrationBuffer
    samples: ${transforms.calibration_samples}
  - _target_: phase_rl.factories.phase_estimator
  - _target_: phase_rl.factories.sync_observation
    phase_key: phase_est
    agent_phase_key: phase
  - _target_: phase_rl.factories.hold_until_observed
    valid_key: phase_est_valid
