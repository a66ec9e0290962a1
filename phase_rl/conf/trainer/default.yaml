# Trainer settings; the schema is phase_rl/trainers/config.py.
supervised:
  epochs: 10
  batch_size: 32
evaluation:
  buffer_samples: [10, 20, 50, 100, 200, 300]
