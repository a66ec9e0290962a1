"""Config schema of the Kuramoto env group; ``hydra.utils.instantiate`` builds the env."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any


class Integrator(StrEnum):
    euler = "euler"
    rk4 = "rk4"


@dataclass
class KuramotoEnvConfig:
    """M oscillators, one of them (``controlled``) driven by the agent's frequency changes.

    ``natural_frequencies`` lists the M - 1 uncontrolled (human-like) oscillators; the agent
    is inserted at index ``controlled`` (default -1: the last one), so M = len + 1.
    Decisions, episode length and dt must be consistent: ``control_period`` and
    ``episode_length_s`` are whole multiples of ``dt`` (the env raises PhaseRLError otherwise).
    See docs/dqn.md for the decisions behind the defaults.
    """

    _target_: str = "phase_rl.envs.KuramotoEnv"
    name: str = "group1"
    natural_frequencies: list[float] = field(
        default_factory=lambda: [4.2568, 4.3143, 4.6691, 4.2951, 4.3623, 2.9433, 4.2184]
    )  # rad/s, the uncontrolled oscillators
    coupling: float = 1.25 / 7  # c, the same on every edge of the adjacency
    sigma_omega: float = 0.1  # rad/s, std of the per-step frequency noise of the uncontrolled ones
    adjacency: Any = "complete"  # "complete", "ring" or an explicit M x M matrix (A[i][j]: i feels j)
    actions: list[float] = field(default_factory=lambda: [round(-0.5 + 0.1 * i, 1) for i in range(11)])
    omega_min: float = 0.5
    omega_max: float = 8.0
    agent_initial_frequency: float | None = None  # None: the group's mean natural frequency
    controlled: int = -1  # index of the agent among the M oscillators (Python-style, -1: last)
    agent_coupled: bool = False  # True: the agent also feels the others (row `controlled` of A)
    dt: float = 0.01
    integrator: Integrator = Integrator.rk4
    control_period: float = 0.1
    episode_length_s: float = 30.0
