# The protocol dataset extended with 18 more synthetic groups (7-24) of new participants,
# used to train phase_rl's estimator: 84 training participants instead of 12, so the network
# cannot learn individual movement shapes. Groups 1-6 are bit-identical to data=synthetic
# and test is still groups 4-6 (participants never seen); the split is made group by group,
# so the validation trials of groups 1-3 are the same as with data=synthetic.
# Groups 15-24 (40 of the 84) are near-sinusoidal, regular movers, like the closed loop's
# motion synthesis (data/synthetic.py: waveform departures, period and amplitude jitter and
# tempo drift scaled by U(0, 0.2)).
source: synthetic
synthetic:
  groups: 24
  sinusoidal_groups: [15, 16, 17, 18, 19, 20, 21, 22, 23, 24]
split:
  train_groups: [1, 2, 3, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24]
  test_groups: [4, 5, 6]
