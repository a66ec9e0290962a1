# The agent sees phases estimated online by the LSTM from synthetic 3-D motion (the paper's
# closed loop): MotionSynthesis -> CalibrationBuffer (the first transforms.calibration_samples
# samples, 3 as in the paper) -> PhaseEstimator -> SyncObservation; the agent holds its
# frequency until every oscillator has an estimate (HoldUntilObserved, docs/decisions/ records 021).
# Drop, add or reorder entries here or in a new file of this folder: no code changes.
name: estimated_phase
chain:
  - _target_: phase_rl.factories.motion_synthesis
  - _target_: phase_rl.transforms.CalibrationBuffer
    samples: ${transforms.calibration_samples}
  - _target_: phase_rl.factories.phase_estimator
  - _target_: phase_rl.factories.sync_observation
    phase_key: phase_est
  - _target_: phase_rl.factories.hold_until_observed
    valid_key: phase_est_valid
