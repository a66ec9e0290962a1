# Wider motions for training and validation (issue 29, item 4): the synthetic protocol with
# finger- to arm-size strokes (20-450 mm peak to peak: amplitude_m is half of it), 0.2-1.5 Hz,
# and four nuisances, each on in 30 % of the trajectories independently (so about 24 % are
# plain): holds of 0.1-1 s at every turning point (each at most half a period), one stop of
# 2-5 s, a change of tempo by 0.6-1.6x (at least 20 %) over 2-4 cycles, a diagonal movement
# axis. Every trajectory's draws are its condition tags (Trajectory.extra; data/synthetic.py).
# A new seed (20261230): no trajectory here is one of data=synthetic/_large/_xl or of the
# report's sets. 48 groups x 4 participants, as data=synthetic_xl: 180 training participants
# (groups 1-45; 30 % of each group's trajectories to validation) and test groups 46-48
# (12 participants), never used for any decision. Groups 24-45 (88 of the 180) are
# near-sinusoidal, regular movers, the share of data=synthetic_xl.
source: synthetic
synthetic:
  seed: 20261230
  groups: 48
  amplitude_m: [0.01, 0.225]
  frequency_hz: [0.2, 1.5]
  sinusoidal_groups: [24, 25, 26, 27, 28, 29, 30, 31, 32, 33, 34, 35, 36, 37, 38, 39, 40, 41, 42, 43, 44, 45]
  turn_dwell_probability: 0.3
  turn_dwell_s: [0.1, 1.0]
  stop_probability: 0.3
  stop_s: [2.0, 5.0]
  speed_change_probability: 0.3
  speed_change: [0.6, 1.6]
  diagonal_probability: 0.3
split:
  train_groups: [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24, 25, 26, 27, 28, 29, 30, 31, 32, 33, 34, 35, 36, 37, 38, 39, 40, 41, 42, 43, 44, 45]
  test_groups: [46, 47, 48]
