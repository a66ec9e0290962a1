# The agent sees phases estimated online by the LSTM from synthetic 3-D motion:
# MotionSynthesis -> CalibrationBuffer (first l = 3 samples) -> PhaseEstimator.
name: estimated_phase
phase_key: phase_est
estimated: true
calibration_samples: 3
