# The agent sees phases estimated online by the LSTM from synthetic 3-D motion:
# MotionSynthesis -> CalibrationBuffer (first transforms.calibration_samples samples, 3 as in
# the paper's closed loop) -> PhaseEstimator. Only what makes the chain is set here, so that
# +experiment=closed_loop merges it over the run's transforms without undoing their overrides.
name: estimated_phase
phase_key: phase_est
estimated: true
