"""What moves ⟨r⟩ in the closed loop: the size of the phase error, or when it happens.

    python scripts/closed_loop_sensitivity.py [overrides ...]   # e.g. transforms.hold_until_observed=false
    python scripts/closed_loop_sensitivity.py trainer.dqn_eval.trials=50   # the systematic part

For each group's shipped agent (5 trials x 30 s, seed 1000, as ``+experiment=closed_loop``)
prints the trials' ⟨r⟩ (up to 10 of them), their mean and the mean paired difference (± its
standard error) from the same trials with the true phases, when the agent sees

* the true phases plus independent Gaussian noise of 0.02 / 0.06 / 0.1 rad;
* the true phases plus 0.8 rad of noise over the first 0.5 / 1 s, then 0.06 rad;
* the estimated phases, but the true ones over the first 2 / 5 s; after 5 s, the estimated
  phase of its own oscillator only, or of the others only;
* the estimated phases over the first 0.11 / 0.5 / 1 s (the hold, then the first estimates), then the true ones;
* the true or the estimated phases, with its first 0.5 / 1 s of decisions held (Δω = 0).
"""

from __future__ import annotations

import logging
import sys
from types import SimpleNamespace

import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from tensordict import TensorDictBase
from torchrl.envs import Transform

import phase_rl.config  # noqa: F401 (registers the config schema)
from phase_rl.envs import make_env
from phase_rl.envs.kuramoto import zero_action_index
from phase_rl.modules.qnet import load_agent
from phase_rl.train import CONF_DIR
from phase_rl.trainers.closed_loop import with_transforms
from phase_rl.trainers.dqn_eval import (
    checkpoint_for,
    group_env_config,
    rollout,
    time_averaged_r,
)


class SeenPhase(Transform):
    """``phase_seen``: ``phase`` plus N(0, sigma) noise, or ``phase_est`` after ``true_steps`` or
    before ``estimated_steps`` (of the oscillators in the mask ``estimated [M]``; None: all);
    ``sigma`` is ``early_sigma`` over the first ``early_steps``."""

    def __init__(self, sigma=0.0, early_sigma=0.0, early_steps=0, true_steps=None, estimated_steps=0, seed=7,
                 estimated=None):
        super().__init__(in_keys=["phase"], out_keys=["phase_seen"])
        self.sigma, self.early_sigma, self.early_steps, self.true_steps = sigma, early_sigma, early_steps, true_steps
        self.estimated_steps, self.estimated = estimated_steps, estimated
        self.generator = torch.Generator().manual_seed(seed)
        self.t = 0

    def _call(self, tensordict: TensorDictBase) -> TensorDictBase:
        phase = tensordict.get("phase")
        if (self.true_steps is not None and self.t >= self.true_steps) or self.t < self.estimated_steps:
            seen = tensordict.get("phase_est")
            if self.estimated is not None:
                seen = torch.where(self.estimated, seen, phase)
        else:
            sigma = self.early_sigma if self.t < self.early_steps else self.sigma
            seen = phase + sigma * torch.randn(phase.shape, generator=self.generator)
        self.t += 1
        return tensordict.set("phase_seen", seen)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self.t = 0
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec):
        observation_spec["phase_seen"] = observation_spec["phase"].clone()
        return observation_spec


class HeldAtFirst:
    """The agent, with its first ``steps`` samples' actions replaced by ``hold``."""

    def __init__(self, actor, hold: int, steps: int):
        self.actor, self.hold, self.steps, self.t = actor, hold, steps, 0

    def reset(self):
        self.t = 0

    def __call__(self, tensordict):
        tensordict = self.actor(tensordict)
        if self.t < self.steps:
            tensordict.set("action", torch.full_like(tensordict.get("action"), self.hold))
        self.t += 1
        return tensordict


def cases(env_cfg) -> list[tuple]:
    """(name, chain, SeenPhase or None, samples of decisions held) of one group; the first one,
    the true phases, is the one the others are paired with."""
    steps = lambda seconds: round(seconds * 100)  # noqa: E731 (dt = 0.01 s)
    agent = torch.zeros(len(env_cfg.natural_frequencies) + 1, dtype=torch.bool)
    agent[env_cfg.controlled] = True
    out = [("true phases", "true_phase", None, 0)]
    out += [(f"true + {s} rad noise", "true_phase", SeenPhase(sigma=s), 0) for s in (0.02, 0.06, 0.1)]
    out += [(f"true + 0.8 rad over the first {s} s, then 0.06", "true_phase",
             SeenPhase(0.06, 0.8, steps(s)), 0) for s in (0.5, 1.0)]
    out += [("estimated phases", "estimated_phase", None, 0)]
    out += [(f"estimated, true over the first {s} s", "estimated_phase", SeenPhase(true_steps=steps(s)), 0)
            for s in (2.0, 5.0)]
    out += [(f"estimated, true over the first 5.0 s, then {which} only", "estimated_phase",
             SeenPhase(true_steps=steps(5.0), estimated=mask), 0)
            for which, mask in (("the agent's own oscillator", agent), ("the others", ~agent))]
    out += [(f"estimated over the first {s} s, then true", "estimated_phase", SeenPhase(estimated_steps=steps(s)), 0)
            for s in (0.11, 0.5, 1.0)]
    out += [(f"{chain.split('_')[0]}, first {s} s of decisions held", chain, None, steps(s))
            for chain in ("true_phase", "estimated_phase") for s in (0.5, 1.0)]
    return out


def main(overrides: list[str]) -> None:
    torch.set_num_threads(1)
    logging.getLogger("torchrl").setLevel(logging.WARNING)  # insert_transform's notice, once per case
    with initialize_config_dir(CONF_DIR, version_base="1.3"):
        cfg = compose("config", overrides=["+experiment=closed_loop", *overrides])
    run = SimpleNamespace(artifacts={})
    ecfg = cfg.trainer.dqn_eval
    for group in ecfg.groups:
        env_cfg = OmegaConf.create(OmegaConf.to_container(group_env_config(cfg, group), resolve=True))
        env_cfg.episode_length_s = float(ecfg.duration_s)
        actor = load_agent(checkpoint_for(cfg, run, group), actions=env_cfg.actions)
        hold = zero_action_index(env_cfg.actions)
        baseline = None
        for name, chain, seen, held in cases(env_cfg):
            chain_cfg = with_transforms(cfg, run, env_cfg, chain)
            if seen is not None:
                chain_cfg.transforms.phase_key = "phase_seen"
            env = make_env(chain_cfg, batch_size=[ecfg.trials], seed=ecfg.seed)
            if seen is not None:  # before SyncObservation (and after PhaseEstimator, if any)
                env.insert_transform(3 if chain_cfg.transforms.estimated else 0, seen)
            policy = HeldAtFirst(actor, hold, held) if held else actor
            r = time_averaged_r(rollout(env, policy, ecfg.duration_s, ecfg.seed)).double()
            baseline = r if baseline is None else baseline  # the first case: the true phases
            difference = r - baseline
            error = difference.std() / len(r) ** 0.5 if len(r) > 1 else float("nan")
            trials = f"{' '.join(f'{float(x):.3f}' for x in r)}; " if len(r) <= 10 else ""
            print(f"{group}, {name}: {trials}mean {float(r.mean()):.4f}, paired difference "
                  f"{float(difference.mean()):+.4f} ± {float(error):.4f}", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
