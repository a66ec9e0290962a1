"""The report of docs/results.md, by one command (stage ``report``, docs/protocol.md):

    python -m phase_rl.train +experiment=report [trainer.report.parts=[...]] [trainer.report.dir=DIR]

Parts, in order: ``tuning`` (the estimator baselines' grid search on ``val``), ``estimators``
(every set, intervals clustered by participant, the buffer table), ``closed_loop`` (three
estimator arms, two motions, two noise levels, fresh seeds), ``control`` (phase locking tuned on
validation seeds, the DQN against every control baseline), ``regimes`` (topology and coupling
normalisation) and ``agent_replay`` (every policy joins replayed groups of the fresh protocol).
Each writes ``<part>.json`` and ``<part>.md`` in ``trainer.report.dir`` (the
run's folder by default) and rewrites ``report.md`` from every part found there, so parts can
run as separate processes into one folder; ``estimators`` and ``closed_loop`` read the tuned
parameters from ``tuning.json`` there.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import platform
import subprocess
from datetime import date
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from phase_rl.errors import PhaseRLError
from phase_rl.modules.lstm import TrainedEstimator
from phase_rl.run import Run, atomic_write_text

log = logging.getLogger("phase_rl")

TITLES = {"tuning": "Estimator baselines tuned on val", "estimators": "Phase estimation",
          "closed_loop": "Closed loop", "control": "Control baselines", "regimes": "Kuramoto regime",
          "agent_replay": "The agent in replayed groups"}


def commit() -> str:
    """The checkout's commit (``+dirty`` with uncommitted changes), or ``unknown``."""
    root = Path(__file__).resolve().parents[3]
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("+dirty" if dirty else "")


def tuned_parameters(folder: Path) -> dict:
    """The tuning part's chosen parameters per baseline (``tuning.json`` in ``folder``)."""
    path = folder / "tuning.json"
    if not path.exists():
        raise PhaseRLError(f"trainer.report.parts: {path} is missing; run the part 'tuning' into this folder first")
    return {name: entry for name, entry in json.loads(path.read_text())["baselines"].items()}


def run_part(cfg: DictConfig, run: Run, part: str, folder: Path) -> dict:
    from phase_rl.evaluation.report import control, estimators, loop, regimes, replay

    if part == "tuning":
        return {"baselines": estimators.run_tuning(cfg)}
    if part == "estimators":
        return estimators.run_estimators(cfg, tuned_parameters(folder))
    if part == "closed_loop":
        return loop.run_loop(cfg, run, tuned_parameters(folder).get("phase_portrait", {}).get("chosen", {}))
    if part == "control":
        return control.run_control(cfg)
    if part == "agent_replay":
        return replay.run_replay(cfg, folder)
    return regimes.run_regimes(cfg)


def _table(part: str, results: dict) -> str:
    from phase_rl.evaluation.report import control, estimators, loop, regimes, replay

    tables = {"tuning": lambda r: estimators.tuning_table(r["baselines"]), "estimators": estimators.estimator_tables,
              "closed_loop": loop.loop_tables, "control": control.control_tables, "regimes": regimes.regime_tables,
              "agent_replay": replay.replay_tables}
    return tables[part](results)


def assemble(folder: Path) -> str:
    """report.md: every part's tables found in ``folder``, each under its heading with its provenance."""
    sections = []
    for part, title in TITLES.items():
        path = folder / f"{part}.md"
        if path.exists():
            meta = json.loads((folder / f"{part}.json").read_text())["provenance"]
            estimator = f", estimator {meta['estimator']}" if "estimator" in meta else ""
            sections.append(f"## {title}\n\ncommit {meta['commit']}{estimator}, {meta['date']}, {meta['machine']}, "
                            f"{meta['seconds']:.0f} s\n\n{path.read_text()}")
    return "# Report (docs/protocol.md)\n\n" + "\n".join(sections)


def run_report(cfg: DictConfig, run: Run) -> None:
    """The ``report`` stage: every part of ``trainer.report.parts`` in order."""
    import time

    rcfg = cfg.trainer.report
    folder = Path(rcfg.dir) if rcfg.dir else run.dir
    folder.mkdir(parents=True, exist_ok=True)
    revision = commit()  # the code the parts run, as it was when they started
    for part in [str(p) for p in rcfg.parts]:
        log.info("report part %s", part)
        start = time.perf_counter()
        results = run_part(cfg, run, part, folder)
        results["provenance"] = {"commit": revision, "date": date.today().isoformat(), "seconds": time.perf_counter() - start,
                                 "estimator": TrainedEstimator.load(cfg.trainer.evaluation.checkpoint).weights_digest(),
                                 "machine": f"{platform.machine()}, {platform.system()}, {_cores()} cores",
                                 "config": OmegaConf.to_container(rcfg, resolve=True, enum_to_str=True)}
        with _locked(folder):
            results = _merged(folder / f"{part}.json", results)
            table = _table(part, results)
            atomic_write_text(folder / f"{part}.json", json.dumps(results, indent=1, default=float) + "\n")
            atomic_write_text(folder / f"{part}.md", table)
            atomic_write_text(folder / "report.md", assemble(folder))
        run.record({"report": {part: str(folder / f"{part}.json")}})
        print(table)


MERGED_KEYS = ("groups", "baselines")  # a part run for some groups (baselines) adds them to the folder's results


@contextlib.contextmanager
def _locked(folder: Path):
    """An exclusive lock on ``folder``'s report, so that parts running side by side merge their results."""
    with open(folder / ".report.lock", "w") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def _merged(path: Path, results: dict) -> dict:
    """``results`` with the groups (or baselines) of the part's earlier results in ``path`` that it did not run."""
    if not path.exists():
        return results
    earlier = json.loads(path.read_text())
    for key in MERGED_KEYS:
        if key in results and key in earlier:
            results[key] = {**earlier[key], **results[key]}
    return results


def _cores() -> int:
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
