"""A natively batched network of noisy Kuramoto oscillators, one of them driven by an agent.

Every env of the batch ``[B]`` holds M oscillators (the M - 1 human-like ones of
``natural_frequencies`` plus the agent at index ``controlled``):

    dθ_i/dt = ω_i(t) + c Σ_j A_ij sin(θ_j − θ_i)          i uncontrolled
    dθ_a/dt = ω_a            (+ the same coupling term if ``agent_coupled``)

with ω_i(t) ~ N(μ_i, σ_ω²) drawn afresh at every sample (held over the sample), c the
coupling and A the adjacency. The coupling sum is evaluated as
``cos θ_i (A sin θ)_i − sin θ_i (A cos θ)_i`` (2 M trigonometric calls instead of M²).

One torchrl step is one sample of ``dt`` seconds, so transforms see every sample. The
action (an index into ``actions``, Δω in rad/s) is applied only on decision samples, the
ones whose ``sample`` count is a multiple of ``control_period / dt``; the ``decision`` key
tells which steps they are. ``reward`` (= ``r``) is the order parameter after every sample;
the DQN trainer aggregates it per decision (phase_rl.trainers.dqn.decision_transitions).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
from omegaconf import DictConfig, ListConfig, OmegaConf
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from phase_rl.errors import PhaseRLError
from phase_rl.signal.circular import order_parameter, wrap

_TOL = 1e-9


def _plain(value: Any) -> Any:
    if isinstance(value, (DictConfig, ListConfig)):
        return OmegaConf.to_container(value, resolve=True, enum_to_str=True)
    return value


def _whole_multiple(value: float, step: float) -> int | None:
    """``value / step`` if it is (within rounding) a positive whole number, else None."""
    ratio = value / step
    count = round(ratio)
    if count >= 1 and abs(ratio - count) < 1e-6 * max(1.0, ratio):
        return count
    return None


def build_adjacency(adjacency: Any, m: int) -> torch.Tensor:
    """The M x M adjacency (float64): ``"complete"``, ``"ring"`` or an explicit matrix."""
    adjacency = _plain(adjacency)
    if isinstance(adjacency, str):
        if adjacency == "complete":
            return torch.ones(m, m, dtype=torch.float64) - torch.eye(m, dtype=torch.float64)
        if adjacency == "ring":
            a = torch.zeros(m, m, dtype=torch.float64)
            idx = torch.arange(m)
            a[idx, (idx + 1) % m] = 1.0
            a[idx, (idx - 1) % m] = 1.0
            a.fill_diagonal_(0.0)
            return a
        raise PhaseRLError(f"env.adjacency: unknown topology {adjacency!r}; use 'complete', 'ring' or an M x M matrix")
    try:
        a = torch.as_tensor(adjacency, dtype=torch.float64)
    except (TypeError, ValueError) as error:
        raise PhaseRLError(f"env.adjacency: not a matrix of numbers ({error})") from None
    if a.shape != (m, m):
        raise PhaseRLError(f"env.adjacency: expected an {m} x {m} matrix (M = {m}), got shape {tuple(a.shape)}")
    if not torch.isfinite(a).all():
        raise PhaseRLError("env.adjacency: contains non-finite values")
    return a


def _check_timing(m: int, dt, control_period, episode_length_s) -> tuple[int, int]:
    """Samples per decision and per episode; a one-line PhaseRLError naming the env key otherwise."""
    if m < 2:
        raise PhaseRLError("env.natural_frequencies: need at least one uncontrolled oscillator (M >= 2)")
    if not (isinstance(dt, (int, float)) and dt > 0 and math.isfinite(dt)):
        raise PhaseRLError(f"env.dt: must be a positive number of seconds, got {dt!r}")
    samples_per_decision = _whole_multiple(float(control_period), float(dt))
    if samples_per_decision is None:
        raise PhaseRLError(
            f"env.control_period: must be a positive whole multiple of env.dt = {dt}, got {control_period!r}"
        )
    episode_samples = _whole_multiple(float(episode_length_s), float(dt))
    if episode_samples is None or episode_samples % samples_per_decision:
        raise PhaseRLError(
            f"env.episode_length_s: must be a positive whole multiple of env.control_period = {control_period}, "
            f"got {episode_length_s!r}"
        )
    return samples_per_decision, episode_samples


def _check_dynamics(m: int, controlled, omega_min, omega_max, actions, integrator, sigma_omega) -> None:
    if not -m <= int(controlled) < m:
        raise PhaseRLError(f"env.controlled: index {controlled} out of range for M = {m} oscillators")
    if not omega_min < omega_max:
        raise PhaseRLError(f"env.omega_min ({omega_min}) must be < env.omega_max ({omega_max})")
    if len(actions) == 0:
        raise PhaseRLError("env.actions: the list of frequency changes is empty")
    if integrator not in ("euler", "rk4"):
        raise PhaseRLError(f"env.integrator: {integrator!r} is not 'euler' or 'rk4'")
    if sigma_omega < 0:
        raise PhaseRLError(f"env.sigma_omega: must be >= 0, got {sigma_omega}")


class KuramotoEnv(EnvBase):
    """B independent Kuramoto networks of M oscillators; the agent changes ω_a by Δω.

    Keyword arguments are the fields of :class:`phase_rl.envs.config.KuramotoEnvConfig`
    plus ``batch_size``, ``device``, ``seed`` and ``dtype``. ``name`` is kept as
    ``self.name`` only.

    Keys (all with leading [B]): ``phase`` [B, M] wrapped to (−π, π], ``omega`` [B, M]
    (the frequencies of the last sample; ω_a for the agent), ``r`` [B, 1], ``decision``
    [B, 1] bool (the action taken in this state is applied), ``sample`` [B, 1] int64
    (samples since reset), ``reward`` [B, 1] (= r), ``done``/``terminated``/``truncated``
    (truncated after ``episode_length_s``; never terminated). The action is a Categorical
    index [B] into ``actions``.
    """

    batch_locked = True

    def __init__(
        self,
        *,
        name: str = "kuramoto",
        natural_frequencies: Sequence[float],
        coupling: float,
        sigma_omega: float = 0.1,
        adjacency: Any = "complete",
        actions: Sequence[float] = tuple(round(-0.5 + 0.1 * i, 1) for i in range(11)),
        omega_min: float = 0.5,
        omega_max: float = 8.0,
        agent_initial_frequency: float | None = None,
        controlled: int = -1,
        agent_coupled: bool = False,
        dt: float = 0.01,
        integrator: str = "rk4",
        control_period: float = 0.1,
        episode_length_s: float = 30.0,
        batch_size: Sequence[int] | int | torch.Size | None = None,
        device: str | torch.device = "cpu",
        seed: int | None = None,
        dtype: torch.dtype = torch.float32,
    ):
        if batch_size is None:
            batch_size = [1]
        batch_size = _plain(batch_size)
        batch_size = torch.Size([batch_size] if isinstance(batch_size, int) else list(batch_size))
        if len(batch_size) != 1 or batch_size[0] < 1:
            raise PhaseRLError(f"batch_size: expected [B] with B >= 1, got {list(batch_size)}")
        super().__init__(device=device, batch_size=batch_size)

        natural = [float(x) for x in _plain(natural_frequencies)]
        actions = [float(x) for x in _plain(actions)]
        m = len(natural) + 1
        samples_per_decision, episode_samples = _check_timing(m, dt, control_period, episode_length_s)
        _check_dynamics(m, controlled, omega_min, omega_max, actions, integrator, sigma_omega)
        if agent_initial_frequency is None:
            agent_initial_frequency = sum(natural) / len(natural)
        if not omega_min <= agent_initial_frequency <= omega_max:
            raise PhaseRLError(
                f"env.agent_initial_frequency: {agent_initial_frequency} is outside [omega_min, omega_max]"
            )

        self.name = name
        self.m = m
        self.controlled = int(controlled) % m
        self.others = [j for j in range(m) if j != self.controlled]
        self.dt = float(dt)
        self.integrator = integrator
        self.samples_per_decision = samples_per_decision
        self.episode_samples = episode_samples
        self.omega_min = float(omega_min)
        self.omega_max = float(omega_max)
        self.sigma_omega = float(sigma_omega)
        self.coupling = float(coupling)
        self.agent_coupled = bool(agent_coupled)
        self.agent_initial_frequency = float(agent_initial_frequency)
        self.action_values = actions
        self._dtype = dtype
        self._set_network(adjacency, natural, actions)
        self._set_specs(batch_size, len(actions))
        self.rng = torch.Generator(device=self.device)
        self._set_seed(seed if seed is not None else int(torch.empty((), dtype=torch.int64).random_().item()))

    def _set_network(self, adjacency: Any, natural: list[float], actions: list[float]) -> None:
        """The coupling matrix, the natural frequencies and the action values, on the env's device."""
        m, dtype, dev = self.m, self._dtype, self.device
        a = build_adjacency(adjacency, m)
        if not self.agent_coupled:
            a[self.controlled, :] = 0.0
        self.adjacency = a.clone()  # float64, for inspection and reference solvers
        # (A sin θ)_i = Σ_j A_ij sin θ_j  →  sin θ @ (c A)ᵀ
        self._coupling_t = (self.coupling * a).t().contiguous().to(dev, dtype)
        mu = torch.tensor(natural[: self.controlled] + [0.0] + natural[self.controlled :], dtype=dtype)
        self.natural_frequencies = mu.to(dev)  # [M], 0 at the agent's place
        agent_mask = torch.zeros(m, dtype=torch.bool)
        agent_mask[self.controlled] = True
        self._agent_mask = agent_mask.to(dev)
        self._actions = torch.tensor(actions, dtype=dtype, device=dev)

    def _set_specs(self, b: torch.Size, n_actions: int) -> None:
        m, dtype, dev = self.m, self._dtype, self.device
        self.observation_spec = Composite(
            phase=Bounded(-math.pi, math.pi, shape=(*b, m), dtype=dtype, device=dev),
            omega=Unbounded(shape=(*b, m), dtype=dtype, device=dev),
            r=Unbounded(shape=(*b, 1), dtype=dtype, device=dev),
            decision=Categorical(2, shape=(*b, 1), dtype=torch.bool, device=dev),
            sample=Unbounded(shape=(*b, 1), dtype=torch.int64, device=dev),
            shape=b,
            device=dev,
        )
        self.action_spec = Categorical(n_actions, shape=b, dtype=torch.int64, device=dev)
        self.reward_spec = Unbounded(shape=(*b, 1), dtype=dtype, device=dev)
        self.done_spec = Composite(
            done=Categorical(2, shape=(*b, 1), dtype=torch.bool, device=dev),
            terminated=Categorical(2, shape=(*b, 1), dtype=torch.bool, device=dev),
            truncated=Categorical(2, shape=(*b, 1), dtype=torch.bool, device=dev),
            shape=b,
            device=dev,
        )

    def get_extra_state(self) -> dict:
        """The env's RNG: with it ``state_dict`` / ``load_state_dict`` continue its draws (resume)."""
        return {"rng": self.rng.get_state()}

    def set_extra_state(self, state: dict) -> None:
        self.rng.set_state(state["rng"].cpu())

    # ------------------------------------------------------------------ dynamics
    def field(self, phase: torch.Tensor, omega: torch.Tensor) -> torch.Tensor:
        """dθ/dt for phases [..., M] and frequencies [..., M] (vectorised, no loop)."""
        s, c = torch.sin(phase), torch.cos(phase)
        return omega + c * (s @ self._coupling_t) - s * (c @ self._coupling_t)

    def integrate(self, phase: torch.Tensor, omega: torch.Tensor) -> torch.Tensor:
        """One sample of dt with ω held over it (explicit Euler or classical RK4); not wrapped."""
        dt = self.dt
        k1 = self.field(phase, omega)
        if self.integrator == "euler":
            return phase + dt * k1
        k2 = self.field(phase + 0.5 * dt * k1, omega)
        k3 = self.field(phase + 0.5 * dt * k2, omega)
        k4 = self.field(phase + dt * k3, omega)
        return phase + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    def _draw_omega(self, agent_omega: torch.Tensor) -> torch.Tensor:
        """ω [B, M]: N(μ_i, σ²) for the uncontrolled ones (a fresh draw), ω_a for the agent."""
        noise = torch.randn(*self.batch_size, self.m, generator=self.rng, device=self.device, dtype=self._dtype)
        omega = self.natural_frequencies + self.sigma_omega * noise
        return torch.where(self._agent_mask, agent_omega, omega)

    def _observation(self, phase: torch.Tensor, omega: torch.Tensor, sample: torch.Tensor) -> dict:
        r = order_parameter(phase).unsqueeze(-1)
        return {
            "phase": phase,
            "omega": omega,
            "r": r,
            "decision": (sample % self.samples_per_decision) == 0,
            "sample": sample,
        }

    # ------------------------------------------------------------------ torchrl API
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        # A fresh state for every env of the batch; EnvBase.reset keeps the entries whose
        # "_reset" mask is False (torchrl's _update_during_reset), so partial resets only
        # change the masked envs. The draws do not depend on the mask (reproducible).
        shape = (*self.batch_size, self.m)
        phase = wrap((torch.rand(shape, generator=self.rng, device=self.device, dtype=self._dtype) * 2 - 1) * math.pi)
        agent = torch.full((*self.batch_size, 1), self.agent_initial_frequency, device=self.device, dtype=self._dtype)
        omega = self._draw_omega(agent)
        sample = torch.zeros((*self.batch_size, 1), dtype=torch.int64, device=self.device)
        done = torch.zeros((*self.batch_size, 1), dtype=torch.bool, device=self.device)
        return TensorDict(
            {**self._observation(phase, omega, sample), "done": done, "terminated": done.clone(), "truncated": done.clone()},
            batch_size=self.batch_size,
            device=self.device,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        phase = tensordict.get("phase")
        omega = tensordict.get("omega")
        sample = tensordict.get("sample")
        action = tensordict.get("action")
        agent = omega[..., self.controlled : self.controlled + 1]
        decision = (sample % self.samples_per_decision) == 0
        changed = (agent + self._actions[action].unsqueeze(-1)).clamp(self.omega_min, self.omega_max)
        agent = torch.where(decision, changed, agent)
        omega = self._draw_omega(agent)
        phase = wrap(self.integrate(phase, omega))
        sample = sample + 1
        obs = self._observation(phase, omega, sample)
        truncated = sample >= self.episode_samples
        return TensorDict(
            {
                **obs,
                "reward": obs["r"].clone(),
                "done": truncated,
                "terminated": torch.zeros_like(truncated),
                "truncated": truncated.clone(),
            },
            batch_size=self.batch_size,
            device=self.device,
        )

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            seed = int(torch.empty((), dtype=torch.int64).random_().item())
        self.rng = torch.Generator(device=self.device)
        self.rng.manual_seed(int(seed))

    def action_index(self, delta_omega: float) -> int:
        """The index of the action closest to ``delta_omega`` rad/s."""
        return int((self._actions - delta_omega).abs().argmin().item())


def zero_action_index(actions: Sequence[float]) -> int:
    """The index of the action Δω = 0 (hold the frequency), which the baselines and the hold need."""
    actions = [float(a) for a in actions]
    index = min(range(len(actions)), key=lambda i: abs(actions[i]))
    if abs(actions[index]) > 1e-9:
        raise PhaseRLError(f"env.actions: holding the frequency needs a Δω = 0 action, got {actions}")
    return index
