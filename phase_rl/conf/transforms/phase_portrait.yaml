# The closed loop with a classical estimator in the LSTM's place: MotionSynthesis ->
# CalibrationBuffer (l = transforms.calibration_samples) -> BaselineEstimator (the streaming
# phase portrait; its parameters: transforms.baseline.parameters, the report passes the
# values tuned on validation) ->
# SyncObservation, and the same hold until every oscillator has an estimate.
name: phase_portrait
chain:
  - _target_: phase_rl.factories.motion_synthesis
  - _target_: phase_rl.transforms.CalibrationBuffer
    samples: ${transforms.calibration_samples}
  - _target_: phase_rl.factories.baseline_estimator
  - _target_: phase_rl.factories.sync_observation
    phase_key: phase_est
  - _target_: phase_rl.factories.hold_until_observed
    valid_key: phase_est_valid
