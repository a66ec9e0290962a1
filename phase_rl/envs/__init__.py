"""Environments: the natively batched Kuramoto network (phase_rl.factories builds it from a config)."""

__all__ = ["KuramotoEnv"]


def __getattr__(name: str):
    # lazy, so that the config schema (phase_rl.envs.config) loads without torch
    if name == "KuramotoEnv":
        from phase_rl.envs.kuramoto import KuramotoEnv

        return KuramotoEnv
    raise AttributeError(name)
