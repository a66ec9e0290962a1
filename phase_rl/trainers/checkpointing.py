"""Training state for ``resume=true``: one implementation for both trainers.

A training state is a ``torch.save`` dict written atomically (a temporary file in the same
folder, then ``os.replace``), so a run killed at any instant leaves either the previous
state or the new one, never half a file. Each trainer decides what goes in it (networks,
optimiser, counters, ...); this module owns the file, the RNG states, the config check and
the logger.

Where the states live, relative to the run directory (``TRAINING_STATES``):

    estimator   checkpoints/training_state.pt
    dqn         dqn/training_state_<env name>.pt

Resuming needs the run directory of the interrupted run:

    python -m phase_rl.train +experiment=estimator resume=true hydra.run.dir=outputs/estimator/<run>
"""

from __future__ import annotations

import os
import random
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from phase_rl.errors import CheckpointError, PhaseRLError
from phase_rl.run import atomic_write, atomic_write_text, load_saved

STATE_KIND = "phase_rl-training-state"
STATE_VERSION = 1

TRAINING_STATES: dict[str, Callable[[DictConfig], Path]] = {
    "estimator": lambda cfg: Path("checkpoints", "training_state.pt"),
    "dqn": lambda cfg: Path("dqn", f"training_state_{cfg.env.name}.pt"),
}

# keys that may change between the interrupted run and its resumption (where to copy the
# result, how often to save): they do not change what is trained
RESUMABLE_CHANGES = {
    "trainer.supervised.save_every",
    "trainer.supervised.checkpoint",
    "trainer.dqn.save_every_frames",
    "trainer.dqn.checkpoint",
}


def training_state_path(cfg: DictConfig, run_dir: Path, stage: str) -> Path:
    """Where ``stage`` keeps its training state in ``run_dir``."""
    return Path(run_dir) / TRAINING_STATES[stage](cfg)


def check_resumable(cfg: DictConfig, run_dir: Path) -> None:
    """``resume=true`` needs the training state of at least one training stage of the run.

    (A stage without a state of its own, e.g. ``dqn`` when the run was killed while the
    estimator trained, then starts from scratch.)
    """
    paths = [training_state_path(cfg, run_dir, stage) for stage in cfg.stages if stage in TRAINING_STATES]
    if not paths:
        raise PhaseRLError(f"resume=true: stages {list(cfg.stages)} have no training state to resume from")
    if not any(path.is_file() for path in paths):
        raise PhaseRLError(f"resume=true: no training state in {paths[0]} (resume needs the interrupted run's "
                           f"directory: hydra.run.dir=<that directory>)")


# ---------------------------------------------------------------------- the file
def save_training_state(path: str | Path, state: dict[str, Any]) -> Path:
    """``torch.save`` ``state`` to ``path`` atomically (temporary file in the same folder, rename)."""
    path = Path(path)
    for stale in path.parent.glob(f".{path.name}.*.tmp"):  # of a writer killed mid-write (one writer per file)
        stale.unlink(missing_ok=True)
    payload = {"kind": STATE_KIND, "version": STATE_VERSION, **state}
    return atomic_write(path, lambda handle: torch.save(payload, handle))


def load_training_state(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """The state saved by :func:`save_training_state`, its tensors on ``map_location``;
    CheckpointError naming the file if it is missing, unreadable or not a training state of
    this version."""
    # our own file (RNG states, a TensorDict of the collector): not weights-only
    return load_saved(Path(path), "training state", "kind", STATE_KIND, STATE_VERSION,
                      map_location=map_location, weights_only=False)


# ---------------------------------------------------------------------- the config it belongs to
def config_sections(cfg: DictConfig, sections: list[str]) -> dict[str, Any]:
    """The plain values of ``sections`` (dotted keys of the root config) to save with a state."""
    values = {}
    for name in sections:
        value = OmegaConf.select(cfg, name)
        values[name] = OmegaConf.to_container(value, resolve=True, enum_to_str=True) if isinstance(value, DictConfig) else value
    return values


ABSENT = "(absent)"  # how a key one side does not have is reported
OFF = (None, False)  # the value a config option added later takes to do what the code did before it
# options added later whose value for what the code did before them is not off
ADDED_NOT_OFF = {"trainer.supervised.loss": "mse"}
# options removed since (rejected experiments, issue 26), with the value that did what the code
# does without them: a state saved with that value resumes, one saved with another is refused
REMOVED_AT = {
    "trainer.supervised.stream_start_share": 0.0,
    "trainer.supervised.stream_start_copies": 0,
    "trainer.supervised.stream_start_buffer_samples": None,
    "trainer.supervised.burn_in": 0,
    "trainer.supervised.burn_in_share": 1.0,
    "model.features.whole_cycle_centre": False,
    "data.synthetic.stepping_groups": [],
    "data.synthetic.tempo_step": 0.1,
    "data.synthetic.tempo_step_s": 0.1,
    "data.synthetic.tempo_step_memory_s": 2.0,
}


def first_difference(saved: Any, current: Any, key: str) -> tuple[str, Any, Any] | None:
    """(dotted key, saved value, current value) of the first difference, or None.

    A key the saved side lacks is no difference where the current value is off (None or
    False; or its ``ADDED_NOT_OFF`` value): options are added off, so such a state was made
    by what the option's off does. A key the current side lacks is none where it is a removed
    option saved at its ``REMOVED_AT`` value (what the code does without it).
    """
    if isinstance(saved, dict) and isinstance(current, dict):
        missing = object()
        for name in sorted(set(saved) | set(current), key=str):
            sub = f"{key}.{name}" if key else str(name)
            if sub in RESUMABLE_CHANGES:
                continue
            was, now = saved.get(name, missing), current.get(name, missing)
            if was is missing and (any(now is off for off in OFF) or ADDED_NOT_OFF.get(sub, missing) == now):
                continue
            if now is missing and sub in REMOVED_AT and REMOVED_AT[sub] == was:
                continue
            if was is missing or now is missing:
                return sub, ABSENT if was is missing else was, ABSENT if now is missing else now
            found = first_difference(was, now, sub)
            if found:
                return found
        return None
    return None if saved == current else (key, saved, current)


def shown(value: Any) -> str:
    """A config value as an error message shows it (an absent key as ``(absent)``)."""
    return value if value is ABSENT else repr(value)


def check_config(path: Path, saved: dict[str, Any], cfg: DictConfig) -> None:
    """Refuse to resume a state trained with another config: CheckpointError naming the first
    differing key (``saved`` is the :func:`config_sections` of the state)."""
    found = first_difference(saved, config_sections(cfg, list(saved)), "")
    if found is not None:
        key, was, now = found
        raise CheckpointError(f"{path}: saved with {key}={shown(was)}, the current config has {key}={shown(now)}; "
                              f"resume with the interrupted run's config")


# ---------------------------------------------------------------------- RNG states
def capture_rng(generators: dict[str, torch.Generator] | None = None) -> dict[str, Any]:
    """The states of the global RNGs (torch, CUDA if initialised, python, numpy) and of ``generators``."""
    state = {
        "torch": torch.get_rng_state(),
        "python": random.getstate(),
        "numpy": np.random.get_state(),
        "generators": {name: g.get_state() for name, g in (generators or {}).items()},
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng(state: dict[str, Any], generators: dict[str, torch.Generator] | None = None) -> None:
    """Set the RNGs to a state of :func:`capture_rng` (the same ``generators`` names)."""
    torch.set_rng_state(state["torch"].cpu())  # (RNG states are CPU byte tensors, wherever loaded)
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([s.cpu() for s in state["cuda"]])
    for name, generator in (generators or {}).items():
        generator.set_state(state["generators"][name].cpu())


# ---------------------------------------------------------------------- the logger
def restore_logger(logger, state: dict[str, Any] | None) -> None:
    """Load a torchrl logger's counters; a CSV logger's files are rewritten from them, so the
    rows logged after the saved state by the interrupted run are not repeated."""
    if logger is None or state is None:
        return
    logger.load_state_dict(state)
    experiment = getattr(logger, "experiment", None)
    scalars = getattr(experiment, "scalars", None)
    if scalars is None or not hasattr(experiment, "files"):
        return  # not a CSV logger: a TensorBoard event file keeps the rows of the interrupted run
    root = Path(experiment.log_dir, "scalars")
    for csv in root.rglob("*.csv") if root.is_dir() else []:
        if csv.relative_to(root).with_suffix("").as_posix() not in scalars:
            csv.unlink()  # a scalar first logged after the saved state
    for name, rows in scalars.items():
        handle = experiment.files.pop(os.path.join(experiment.log_dir, "scalars", f"{name}.csv"), None)
        if handle is not None:
            handle.close()  # reopened (append) at the next row
        atomic_write_text(root / f"{name}.csv", "".join(f"{step},{float(value)}\n" for step, value in rows))
