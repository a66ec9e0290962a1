# The paper's estimator exactly: raw calibrated position + velocity, min-max normalised.
window: 10
hidden_size: 128
num_layers: 1
dropout: 0.2
streaming: false
features:
  scale: none
