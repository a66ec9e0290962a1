# phase_rl's default estimator: the paper's LSTM (128 units, dropout 0.2) run in streaming
# mode (state carried sample to sample) on adaptively calibrated, phase-portrait-scaled
# features (see docs/decisions.md).
window: 10
hidden_size: 128
num_layers: 1
dropout: 0.2
streaming: true
features:
  scale: adaptive
  time_constant_s: 3.0
  running_axis: true
  handover_s: 20.0  # the whole-cycle centre after a buffer shorter than 20 s (docs/decisions.md)
  half_cycle_centre: true  # the first cycle: the half cycle between the turning points, after a buffer under 1 s
  harmonic_centre: true  # until the second turning point: centre and amplitude of a harmonic fit, after a buffer of <= 10 samples
