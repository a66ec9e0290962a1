# @package _global_
# The paper's closed loop: the trained DQN (shipped checkpoints by default) on group 1 and
# group 2, 5 trials x 30 s on fixed seeds, with true and with LSTM-estimated phases.
name: closed_loop
stages: [closed_loop]
