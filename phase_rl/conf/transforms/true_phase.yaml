# The agent sees the true phases of the simulation.
name: true_phase
phase_key: phase
estimated: false
