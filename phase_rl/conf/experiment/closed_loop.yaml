# @package _global_
# The paper's closed loop: the trained DQN (shipped checkpoints by default) on group 1 and
# group 2, 5 trials x 30 s on fixed seeds, with true and with LSTM-estimated phases.
# The estimated arm runs the run's transforms chain (estimated_phase here; `transforms=NAME`
# or `transforms.chain=[...]` change it), the true arm conf/transforms/true_phase.yaml.
defaults:
  - override /transforms: estimated_phase
name: closed_loop
stages: [closed_loop]
