# The embedded default: the synthetic protocol dataset (6 groups x 4 participants x
# 2 conditions x 6 trials, 100 Hz), generated on first use and cached in cache_dir.
source: synthetic
