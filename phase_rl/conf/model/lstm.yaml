# phase_rl's default estimator: the paper's LSTM (128 units, dropout 0.2) run in streaming
# mode (state carried sample to sample) on adaptively calibrated, phase-portrait-scaled
# features (see docs/decisions/ records 003, 009, 022, 033, 034, 055, 059). The features are the schema's
# defaults (phase_rl/signal/features.py, FeatureConfig), those of the shipped estimator: scale
# adaptive, time constant 3 s, running axis; the whole-cycle centre after a buffer shorter
# than 20 s (handover_s), and after it wherever the running mean lags it (drift_gate); the
# first cycle's half-cycle centre after a buffer under 1 s (half_cycle_centre); until the
# second turning point the centre and amplitude of a harmonic fit, after a buffer of <= 10
# samples (harmonic_centre); the running amplitudes started from the buffer's (buffer_statistics).
window: 10
hidden_size: 128
num_layers: 1
dropout: 0.2
streaming: true
