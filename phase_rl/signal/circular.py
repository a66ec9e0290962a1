"""Circular quantities: wrapping, the circular error, and its summaries."""

from __future__ import annotations

import math

import numpy as np
import torch


def wrap(phase: torch.Tensor) -> torch.Tensor:
    """Wrap radians to (-pi, pi]."""
    wrapped = torch.remainder(phase + math.pi, 2 * math.pi) - math.pi
    return wrapped.masked_fill(wrapped == -math.pi, math.pi)


def wrap_numpy(phase: np.ndarray | float) -> np.ndarray | float:
    """:func:`wrap` for numpy arrays, and for a float (then a float: Python's ``%`` is numpy's and
    torch's remainder); the live agent's per-sample path. The same values."""
    if isinstance(phase, float):
        wrapped = (phase + math.pi) % (2 * math.pi) - math.pi
        return math.pi if wrapped == -math.pi else wrapped
    wrapped = np.remainder(np.asarray(phase) + math.pi, 2 * math.pi) - math.pi
    return np.where(wrapped == -math.pi, math.pi, wrapped)


def circular_error(estimate: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """|angle(exp(j(target - estimate)))| in [0, pi], elementwise; NaN where either is NaN."""
    return wrap(target - estimate).abs()


def per_trajectory_error(error: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean error over the time axis of ``error [..., T]`` where ``mask`` is True.

    Rows with no scored sample give NaN.
    """
    mask = mask & torch.isfinite(error)
    total = torch.where(mask, error, torch.zeros_like(error)).sum(-1)
    count = mask.sum(-1)
    return torch.where(count > 0, total / count.clamp(min=1), torch.full_like(total, float("nan")))


def orientation_free_error(estimate: torch.Tensor, target: torch.Tensor,
                           mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean circular error per trajectory ``[...]`` of ``estimate [..., T]`` against ``target``
    or ``target + pi``, whichever is lower over the samples of ``mask``, and where it is the
    latter (``reversed [...]``).

    The sign of a movement's principal direction is a convention (the labels': its largest lab
    component positive) that is a coin toss for a diagonal axis; an estimator may fix it either
    way, once (docs/decisions/044-orientation-fixed-once.md), and is scored in the orientation it
    chose: one choice per trajectory, never per sample.
    """
    straight = per_trajectory_error(circular_error(estimate, target), mask)
    turned = per_trajectory_error(circular_error(estimate, target + math.pi), mask)
    reversed_ = turned < straight
    return torch.where(reversed_, turned, straight), reversed_


def excess_jumps(estimate: torch.Tensor, reference: torch.Tensor, valid: torch.Tensor,
                 threshold: float = 1.0) -> torch.Tensor:
    """Per trajectory ``[...]``: the steps between consecutive samples of ``estimate [..., T]``
    that exceed the ``reference``'s own step (the motion's phase) by more than ``threshold`` rad,
    where both samples are ``valid`` (issue 29: a controller must never see the phase jump)."""
    step = wrap(estimate.diff(dim=-1)).abs() - wrap(reference.diff(dim=-1)).abs()
    both = valid[..., 1:] & valid[..., :-1]
    return ((step > threshold) & both).sum(-1)


def set_summary(per_trajectory: torch.Tensor) -> dict[str, float]:
    """Mean ± std (population std, as the paper) over trajectories, ignoring NaN rows."""
    values = per_trajectory[torch.isfinite(per_trajectory)].double()
    if values.numel() == 0:
        return {"mean": float("nan"), "std": float("nan"), "n": 0}
    return {"mean": values.mean().item(), "std": values.std(unbiased=False).item(), "n": int(values.numel())}


def order_parameter(phases: torch.Tensor) -> torch.Tensor:
    """Kuramoto order parameter r = |mean_i exp(j theta_i)| over the last axis."""
    return torch.sqrt(torch.cos(phases).mean(-1) ** 2 + torch.sin(phases).mean(-1) ** 2)


def order_parameter_numpy(phases: np.ndarray) -> np.ndarray:
    """:func:`order_parameter` for numpy arrays (the live agent's per-sample path; ``sum / M``
    is the mean, without ``ndarray.mean``'s overhead)."""
    m = phases.shape[-1]
    return np.sqrt((np.cos(phases).sum(-1) / m) ** 2 + (np.sin(phases).sum(-1) / m) ** 2)
