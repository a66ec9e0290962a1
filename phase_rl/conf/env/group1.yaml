# Group 1 of Alderisio et al. 2017 (as in the authors' public code): 7 human-like
# oscillators + the agent (M = 8), c = 1.25 / 7, on a ring (docs/dqn.md: why a ring).
name: group1
natural_frequencies: [4.2568, 4.3143, 4.6691, 4.2951, 4.3623, 2.9433, 4.2184]
coupling: 0.17857142857142858
adjacency: ring
