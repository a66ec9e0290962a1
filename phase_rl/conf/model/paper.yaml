# The paper's estimator exactly: raw calibrated position + velocity, min-max normalised.
# Every feature option that is on by default (the shipped estimator's) is off here.
window: 10
hidden_size: 128
num_layers: 1
dropout: 0.2
streaming: false
features:
  scale: none
  handover_s: null
  half_cycle_centre: false
  harmonic_centre: false
  buffer_statistics: false
  drift_gate: false
