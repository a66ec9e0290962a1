"""cfg -> objects: the Kuramoto env with its transform chain, and the chain's pieces.

The only module below the stages that reads the root config. The chain of an env is
``cfg.transforms.chain``, a YAML list of ``_target_`` entries (phase_rl/conf/transforms/)
that :func:`build_chain` instantiates with Hydra, in order. An entry names a transform class
(any TorchRL transform: ``torchrl.envs.StepCounter``, ``phase_rl.transforms.CalibrationBuffer``)
or one of the builders below, which take what a transform needs from elsewhere in the
config (the env's index of the agent, the reference motion of the data, the estimator
checkpoint) or from the env being built (its seed, its device). An entry gets those as
keyword arguments when its target's signature names them (``cfg``, ``seed``, ``device``)
and does not set them itself. Adding, dropping or reordering a transform is a YAML change.
"""

from __future__ import annotations

import functools
import inspect
from collections.abc import Sequence
from pathlib import Path

import torch
from hydra.errors import InstantiationException
from hydra.utils import get_object, instantiate
from omegaconf import DictConfig, OmegaConf
from torchrl.envs import Compose, Transform, TransformedEnv

from phase_rl.device import resolve_device
from phase_rl.envs.kuramoto import zero_action_index
from phase_rl.errors import PhaseRLError
from phase_rl.modules.lstm import TrainedEstimator
from phase_rl.signal.motion import reference_parameters
from phase_rl.transforms import (
    BaselineEstimator,
    HoldUntilObserved,
    MotionSynthesis,
    PhaseEstimator,
    PhaseNoise,
    SyncObservation,
)
from phase_rl.transforms.seeding import noise_seed

NOISE_UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
CONTEXT = ("cfg", "seed", "device")  # what build_chain hands an entry whose target asks for it


# ---------------------------------------------------------------------- builders of chain entries
def reference_trajectory(cfg: DictConfig) -> torch.Tensor:
    """Positions ``[T, 3]`` of ``cfg.transforms.motion.reference``: a recording path or ``<split>:<index>``."""
    reference = str(cfg.transforms.motion.reference)
    split, _, index = reference.partition(":")
    if split in ("train", "val", "test") and index.isdigit():
        from phase_rl.data.dataset import load_dataset, split_dataset

        trajectories = split_dataset(load_dataset(cfg.data), cfg.data.split)[split]
        if int(index) >= len(trajectories):
            raise PhaseRLError(f"transforms.motion.reference: {reference!r}, but {split} has {len(trajectories)} trajectories")
        return torch.from_numpy(trajectories[int(index)].positions)
    from phase_rl.data.recordings import read_recording

    if not Path(reference).exists():
        raise PhaseRLError(f"transforms.motion.reference: {reference!r} is neither <split>:<index> nor an existing file")
    return torch.from_numpy(read_recording(reference, marker=cfg.data.marker, unit=cfg.data.unit).require_data().positions)


def motion_synthesis(cfg: DictConfig, seed: int, **keys) -> MotionSynthesis:
    """MotionSynthesis with the axes of ``transforms.motion.reference`` and its noise, the
    env's ``"motion"`` noise stream (``noise_seed``); ``transforms.motion.waveform=strokes``:
    each oscillator with the stroke shape of a participant of the synthetic protocol."""
    motion = cfg.transforms.motion
    alpha, beta = reference_parameters(reference_trajectory(cfg))
    noise_m = float(motion.noise) * NOISE_UNITS[str(motion.noise_unit)]
    waveform = None
    if str(motion.waveform) == "strokes":
        from phase_rl.data.config import SyntheticConfig
        from phase_rl.data.synthetic import stroke_waveforms

        oscillators = len(cfg.env.natural_frequencies) + 1
        waveform = torch.from_numpy(stroke_waveforms(SyntheticConfig(seed=int(motion.stroke_seed)), 1, oscillators))
    return MotionSynthesis(alpha, beta, noise_m, seed=noise_seed(seed, "motion"), waveform=waveform, **keys)


def phase_estimator(cfg: DictConfig, device: torch.device, **keys) -> PhaseEstimator:
    """PhaseEstimator of ``transforms.checkpoint`` (None: the shipped estimator) run by ``transforms.backend``."""
    estimator = TrainedEstimator.load(cfg.transforms.checkpoint, device)
    return PhaseEstimator(estimator, backend=str(cfg.transforms.backend), **keys)


def baseline_estimator(cfg: DictConfig, **keys) -> BaselineEstimator:
    """BaselineEstimator of ``transforms.baseline`` at the env's rate (1 / ``env.dt``)."""
    baseline = cfg.transforms.baseline
    parameters = OmegaConf.to_container(baseline.parameters, resolve=True)
    return BaselineEstimator(str(baseline.name), 1.0 / float(cfg.env.dt), parameters, **keys)


def sync_observation(cfg: DictConfig, phase_key: str = "phase", agent_phase_key: str | None = None,
                     **keys) -> SyncObservation:
    """SyncObservation of ``phase_key`` around the env's agent (``env.controlled``)."""
    return SyncObservation(phase_key=phase_key, controlled=int(cfg.env.controlled), agent_phase_key=agent_phase_key,
                           **keys)


def hold_until_observed(cfg: DictConfig, valid_key: str = "phase_est_valid") -> HoldUntilObserved:
    """HoldUntilObserved with the env's Δω = 0 action."""
    return HoldUntilObserved(zero_action_index(cfg.env.actions), valid_key=valid_key)


# ---------------------------------------------------------------------- the chain and the env
def _instantiate_entry(entry: DictConfig, index: int, context: dict) -> Transform:
    target = entry.get("_target_") if isinstance(entry, DictConfig) else None
    if target is None:
        raise PhaseRLError(f"transforms.chain[{index}]: needs a _target_ (a transform class or a phase_rl.factories builder)")
    try:
        parameters = inspect.signature(get_object(str(target))).parameters
        given = {name: value for name, value in context.items() if name in parameters and name not in entry}
        transform = instantiate(entry, _partial_=True)(**given)  # (the context is no config: not merged into it)
    except InstantiationException as error:
        cause = error.__cause__
        if isinstance(cause, PhaseRLError):
            raise cause from None
        raise PhaseRLError(f"transforms.chain[{index}] ({target}): {str(cause or error).splitlines()[0]}") from None
    except (ImportError, AttributeError, ValueError, TypeError) as error:
        raise PhaseRLError(f"transforms.chain[{index}]: {target!r} cannot be built ({error})") from None
    if not isinstance(transform, Transform):
        raise PhaseRLError(f"transforms.chain[{index}]: {target} made a {type(transform).__name__}, not a TorchRL Transform")
    return transform


def build_chain(cfg: DictConfig, seed: int | None = None, device: str | torch.device = "cpu",
                phase_noise: float = 0.0) -> list[Transform]:
    """The transforms of ``cfg.transforms.chain``, in order, for an env seeded ``seed``
    (default ``cfg.seed``) on ``device``.

    ``phase_noise > 0`` (the DQN's training env, ``trainer.dqn.phase_noise``) puts a PhaseNoise
    in front of every SyncObservation, which then reads the noisy phases; its noise is the
    env's ``"phase_noise"`` stream.
    """
    seed = int(cfg.seed if seed is None else seed)
    context = {"cfg": cfg, "seed": seed, "device": resolve_device(device)}
    transforms: list[Transform] = []
    for index, entry in enumerate(cfg.transforms.chain):
        transform = _instantiate_entry(entry, index, context)
        if phase_noise > 0 and isinstance(transform, SyncObservation):
            noisy = f"{transform.phase_key}_noisy"
            transforms.append(PhaseNoise(float(phase_noise), seed=noise_seed(seed, "phase_noise"),
                                         in_key=transform.phase_key, out_key=noisy))
            transform = sync_observation(cfg, noisy, transform.agent_phase_key, omega_key=transform.omega_key,
                                         out_key=transform.out_key)
        transforms.append(transform)
    return transforms


def observed_phase_key(env: TransformedEnv) -> str:
    """The key of the phases the agent's observation is made of (its SyncObservation's)."""
    for transform in env.transform:
        if isinstance(transform, SyncObservation):
            return transform.phase_key
    raise PhaseRLError("transforms.chain: no SyncObservation, so the agent has no observation")


def make_env(cfg: DictConfig, batch_size: Sequence[int] | int, device: str | torch.device = "cpu", *,
             seed: int | None = None, phase_noise: float = 0.0) -> TransformedEnv:
    """``KuramotoEnv`` from ``cfg.env`` (Hydra instantiate) + :func:`build_chain`, seeded ``seed``
    (default ``cfg.seed``): the env's generator and the transforms' noise streams.

    Everything is created on ``device`` (the env's state, specs and RNG; the transforms
    create their state on the device of the tensordicts they see). An invalid ``device``
    raises a one-line PhaseRLError naming ``device``.
    """
    batch_size = [batch_size] if isinstance(batch_size, int) else list(batch_size)
    device = resolve_device(device)
    seed = int(cfg.seed if seed is None else seed)
    try:
        base = instantiate(cfg.env, batch_size=batch_size, device=str(device), seed=seed)
    except InstantiationException as error:
        if isinstance(error.__cause__, PhaseRLError):
            raise error.__cause__ from None
        raise
    return TransformedEnv(base, Compose(*build_chain(cfg, seed, device, phase_noise)))


def make_worker_env(cfg: dict, batch_size: int, device: str, seed: int, phase_noise: float = 0.0) -> TransformedEnv:
    """``make_env`` for one worker of a multi-process collector (picklable: a top-level
    function, used through ``functools.partial`` over a plain config dict).

    ``cfg`` is ``OmegaConf.to_container(cfg, resolve=True)``; ``seed`` the worker's seed: it
    seeds the env, the transforms' noise (streams derived from it) and the worker's global torch RNG
    (the exploration of the ε-greedy policy).
    """
    torch.manual_seed(int(seed))
    worker_cfg = OmegaConf.create(cfg)
    worker_cfg.seed = int(seed)
    return make_env(worker_cfg, batch_size=[int(batch_size)], device=device, seed=int(seed), phase_noise=phase_noise)


def worker_env_fns(cfg: DictConfig, batch_size: int, device: torch.device, seeds: Sequence[int],
                   phase_noise: float = 0.0) -> list:
    """Picklable constructors of :func:`make_worker_env`, one per seed (no DictConfig, no lambda)."""
    plain = OmegaConf.to_container(cfg, resolve=True, enum_to_str=True)
    return [functools.partial(make_worker_env, plain, batch_size, str(device), int(s), phase_noise) for s in seeds]
