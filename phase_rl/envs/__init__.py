"""Environments: the natively batched Kuramoto network and the factory of the full chain."""

from phase_rl.envs.kuramoto import KuramotoEnv, make_env, observation_transforms

__all__ = ["KuramotoEnv", "make_env", "observation_transforms"]
