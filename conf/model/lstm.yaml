# phase_rl's default estimator: the paper's network (w = 10, LSTM 128, dropout 0.2)
# on causally scaled features (see docs/decisions.md).
window: 10
hidden_size: 128
num_layers: 1
dropout: 0.2
streaming: false
features:
  scale: running
  time_constant_s: 2.0
