# Group 2 of Alderisio et al. 2017 (as in the authors' public code): c = 4.40 / 7, on a
# ring (docs/dqn.md: on the complete graph this group locks by itself and no agent can
# beat one more Kuramoto oscillator).
name: group2
natural_frequencies: [2.7151, 2.9299, 4.0344, 2.1476, 3.9117, 3.7429, 3.2827]
coupling: 0.6285714285714286
adjacency: ring
