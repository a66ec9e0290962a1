# Root config: `python -m phase_rl.train +experiment=NAME [key=value ...]`.
# The schema (types, allowed keys) is phase_rl/config.py.
defaults:
  - base_config
  - data: synthetic
  - model: lstm
  - env: group1
  - transforms: true_phase
  - _self_

hydra:
  run:
    dir: outputs/${name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${name}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
