# data=synthetic_xl with the tempo of groups 37-48 (48 of its near-sinusoidal, regular movers)
# moving in steps, as the closed loop's agent moves its frequency (data/synthetic.py,
# "Stepping tempo"); the rest, the split and the test set are those of synthetic_xl.
# synthetic_xl: the protocol dataset extended with 42 more synthetic groups (7-48) of new participants:
# 180 training participants, against 84 in data=synthetic_large (whose groups 1-24 are
# bit-identical here). Groups 1-6 are those of data=synthetic and test is still groups 4-6;
# the split is made group by group, so the validation trials of groups 1-3 are unchanged.
# Groups 15-24 and 37-48 (88 of the 180) are near-sinusoidal, regular movers, about the
# share of data=synthetic_large.
source: synthetic
synthetic:
  groups: 48
  sinusoidal_groups: [15, 16, 17, 18, 19, 20, 21, 22, 23, 24, 37, 38, 39, 40, 41, 42, 43, 44, 45, 46, 47, 48]
  stepping_groups: [37, 38, 39, 40, 41, 42, 43, 44, 45, 46, 47, 48]
split:
  train_groups: [1, 2, 3, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24, 25, 26, 27, 28, 29, 30, 31, 32, 33, 34, 35, 36, 37, 38, 39, 40, 41, 42, 43, 44, 45, 46, 47, 48]
  test_groups: [4, 5, 6]
