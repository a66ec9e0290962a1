"""Train and evaluate: ``python -m phase_rl.train [+experiment=NAME] [key=value ...]``.

    python -m phase_rl.train +experiment=NAME [key=value ...]     one run
    python -m phase_rl.train -m +experiment=NAME key=a,b [...]    a sweep (docs/sweeps.md)

A run is a list of stages (``stages`` in the config) executed in order in one Hydra
run directory (printed last; outputs/<name>/<date>); each stage records its metrics into
results.json there. Any config value can be overridden (model.hidden_size=64, env=group2);
a misspelt key, a wrong type or an unknown stage is refused in one line before anything runs.
"""

from __future__ import annotations

import importlib
import json
import logging
import sys
import traceback
from pathlib import Path
from typing import TYPE_CHECKING

from phase_rl.errors import PhaseRLError
from phase_rl.run import Run, atomic_write_text

if TYPE_CHECKING:
    from omegaconf import DictConfig

log = logging.getLogger("phase_rl")

STAGES = {
    "estimator": "phase_rl.trainers.supervised:train_estimator",
    "estimator_eval": "phase_rl.evaluation.estimator_eval:evaluate_estimator",
    "dqn": "phase_rl.trainers.dqn:train_dqn",
    "dqn_eval": "phase_rl.evaluation.dqn_eval:evaluate_agents",
    "closed_loop": "phase_rl.evaluation.closed_loop:run_closed_loop",
    "gap_eval": "phase_rl.evaluation.gaps:evaluate_gaps",
    "error_budget": "phase_rl.evaluation.error_budget:evaluate_error_budget",
    "condition_budget": "phase_rl.evaluation.condition_budget:evaluate_condition_budget",
    "agent_replay": "phase_rl.evaluation.agent_replay:run_agent_replay",
    "report": "phase_rl.evaluation.report:run_report",
}


def resolve_stage(name: str):
    if name not in STAGES:
        raise PhaseRLError(f"stages: unknown stage {name!r}; known: {', '.join(STAGES)}")
    module, function = STAGES[name].split(":")
    return getattr(importlib.import_module(module), function)


def check_config(cfg: DictConfig) -> list:
    """What is refused before a run directory is written: unknown stages, the schemas' own
    checks, a checkpoint to fine-tune that is missing or does not fit. Returns the stages."""
    from omegaconf import OmegaConf

    for name in cfg.stages:
        if name not in STAGES:
            raise PhaseRLError(f"stages: unknown stage {name!r}; known: {', '.join(STAGES)}")
    stages = [resolve_stage(name) for name in cfg.stages]
    OmegaConf.to_object(cfg.model)
    OmegaConf.to_object(cfg.trainer)
    OmegaConf.to_object(cfg.transforms)
    if "estimator" in cfg.stages and cfg.trainer.supervised.init_checkpoint is not None:
        from phase_rl.trainers.supervised import fine_tuning_parent

        fine_tuning_parent(cfg)  # the checkpoint to fine-tune exists and fits the model
    return stages


def run_stages(cfg: DictConfig, run_dir: Path) -> Run:
    """Run every stage of ``cfg.stages`` in ``run_dir``; returns the finished Run."""
    import torch
    from omegaconf import OmegaConf

    stages = check_config(cfg)
    run = Run(dir=run_dir)
    if cfg.resume:  # the training stages continue from their states (phase_rl.trainers.checkpointing)
        from phase_rl.trainers.checkpointing import check_resumable

        check_resumable(cfg, run_dir)
        run.results = previous_results(run_dir)
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    atomic_write_text(run_dir / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True))
    run.record({"name": cfg.name, "stages": list(cfg.stages)})
    for name, stage in zip(cfg.stages, stages):
        log.info("stage %s", name)
        stage(cfg, run)
    run.record({"finished": True})  # every stage done (phase_rl.report tells killed jobs apart)
    return run


def previous_results(run_dir: Path) -> dict:
    """The results.json of an interrupted run (its stages record theirs again as they finish)."""
    try:
        results = json.loads((run_dir / "results.json").read_text())
    except (OSError, ValueError):
        return {}
    if not isinstance(results, dict):
        return {}
    results.pop("finished", None)
    return results


def record_failure(hydra_cfg: DictConfig, run_dir: Path, error: Exception) -> None:
    """A failed job of a sweep: one line on stderr and ``failed.json`` in its directory."""
    overrides = list(hydra_cfg.overrides.task)
    lines = str(error).strip().splitlines()
    message = lines[0] if lines else type(error).__name__
    failure = {"job": hydra_cfg.job.num, "overrides": overrides, "error": message}
    if not isinstance(error, PhaseRLError):  # a bug, not a user's mistake: keep the traceback
        failure["error"] = message = f"{type(error).__name__}: {message}"
        failure["traceback"] = traceback.format_exc()
    atomic_write_text(run_dir / "failed.json", json.dumps(failure, indent=2) + "\n")
    print(f"job {hydra_cfg.job.num} ({' '.join(overrides)}) failed: {message}", file=sys.stderr)


def job(cfg: DictConfig) -> None:
    """One Hydra job (``@hydra.main``'s function): the stages, one line for a user's mistake."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    hydra_cfg = HydraConfig.get()
    run_dir = Path(hydra_cfg.runtime.output_dir)
    try:
        run_stages(cfg, run_dir)
    except Exception as error:
        if hydra_cfg.mode == RunMode.MULTIRUN:  # one failed job must not stop the sweep
            record_failure(hydra_cfg, run_dir, error)
            return
        if isinstance(error, PhaseRLError):
            print(f"error: {error}", file=sys.stderr)
            sys.exit(2)
        raise
    print(f"run directory: {run_dir}")


def main(argv: list[str] | None = None) -> int:
    """``--help``, the checks of the command line before Hydra, then the job (phase_rl.launch)."""
    from phase_rl import launch

    return launch.main(argv, doc=__doc__, stages=STAGES, check=check_config, job=job)


if __name__ == "__main__":
    sys.exit(main())
