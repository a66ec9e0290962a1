"""Aggregate a sweep: one table of the swept values against the metrics of every job.

    python -m phase_rl.report DIR [metrics=a,b] [metric=NAME] [x=KEY] [plot=false]

DIR is a multirun directory (``python -m phase_rl.train -m ...``; its jobs are the folders
holding ``.hydra/overrides.yaml``). Prints a markdown table on stdout, writes the same table
as DIR/report.csv and a plot of one metric against one swept value as
DIR/report_<metric>_vs_<key>.png.

- Metrics are the numeric scalars of each job's results.json, flattened into dotted keys
  (``val_error_mean``, ``groups.group1.dqn.r_mean``). ``metrics=`` picks the columns: keys
  or glob patterns, comma-separated (``metrics='groups.*.dqn.r_mean'``; ``metrics='*'`` for
  all). Default: the top-level scalars; where there are none, every ``*_mean`` and ``*loss``.
- Swept keys are the overrides that vary across jobs or were given as a sweep (``a=1,2``).
- A job without results.json, or with the failed.json a failed job writes, is a ``failed``
  row with its overrides and its error; one whose results.json is not marked ``finished``
  (still running, or killed past a time limit) is ``incomplete``.
- The plot: ``metric=`` (default: the first metric column) against ``x=`` (default: the first
  swept key other than ``seed``); one line for each combination of the other swept keys,
  the mean (± std) over seeds where ``seed`` is swept.
"""

from __future__ import annotations

import csv
import difflib
import io
import json
import math
import re
import sys
from dataclasses import dataclass, field
from fnmatch import fnmatchcase
from pathlib import Path
from typing import Any

from omegaconf import OmegaConf

from phase_rl import cli
from phase_rl.cli import option
from phase_rl.errors import PhaseRLError
from phase_rl.run import atomic_write, atomic_write_text


@dataclass
class ReportConfig:
    dir: str = option("???", "the multirun directory (python -m phase_rl.train -m ...) or one run directory")
    metrics: str | None = option(None, "columns: comma-separated keys or glob patterns ('*': all); null: the default columns")
    metric: str | None = option(None, "the plotted metric; null: the first metric column")
    x: str | None = option(None, "the swept key on the plot's x axis; null: the first swept key other than seed")
    plot: bool = option(True, "draw DIR/report_<metric>_vs_<x>.png")


COMMAND = cli.Command(
    "report",
    __doc__,
    ReportConfig,
    examples=(
        "python -m phase_rl.report multirun/estimator/2025-01-01_12-00-00",
        "python -m phase_rl.report DIR 'metrics=*' plot=false",
        "python -m phase_rl.report DIR metrics='groups.*.dqn.r_mean' x=trainer.dqn.lr",
    ),
    positional="dir",
)


@dataclass
class Job:
    dir: Path
    num: int | None
    overrides: dict[str, str]
    results: dict[str, Any] | None
    error: str | None  # why the job failed or is incomplete; None: it finished
    status: str = "ok"  # ok (every stage finished), failed, incomplete (no failed.json, not finished)
    metrics: dict[str, float] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.status == "ok"


def parse(argv: list[str]) -> ReportConfig:
    return cli.parse(COMMAND, argv)


# --- reading a sweep -------------------------------------------------------------------


def _override_items(lines: list[str]) -> list[tuple[str, str, bool]]:
    """(key, value, is_sweep) of Hydra override strings, in order."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parser = OverridesParser.create()
    items = []
    for line in lines:
        try:
            override = parser.parse_override(line)
            key = override.get_key_element().lstrip("+~")
            sweep = override.is_sweep_override()
            value = line.partition("=")[2] if sweep or override.value() is None else override.get_value_element_as_str()
            items.append((key, value, sweep))
        except Exception:  # not Hydra syntax (a hand-edited file): key=value as written
            key, _, value = line.partition("=")
            items.append((key.lstrip("+~"), value, "," in value))
    return items


def flatten(results: dict[str, Any], prefix: str = "") -> dict[str, float]:
    """The numeric scalars of a nested dict as ``{"a.b.c": value}`` (lists and strings skipped)."""
    flat: dict[str, float] = {}
    for key, value in results.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            flat.update(flatten(value, f"{name}."))
        elif isinstance(value, (int, float)) and not isinstance(value, bool):
            flat[name] = float(value)
    return flat


def _job_num(job_dir: Path) -> int | None:
    try:
        num = OmegaConf.load(job_dir / ".hydra" / "hydra.yaml").hydra.job.get("num")
        return int(num) if num is not None else None
    except Exception:
        match = re.match(r"\d+", job_dir.name)
        return int(match.group()) if match else None


def read_job(job_dir: Path) -> Job:
    lines = OmegaConf.to_container(OmegaConf.load(job_dir / ".hydra" / "overrides.yaml"))
    overrides = {key: value for key, value, _ in _override_items([str(line) for line in lines or []])}
    results, error = None, None
    if (job_dir / "results.json").is_file():
        try:
            results = json.loads((job_dir / "results.json").read_text())
        except (OSError, ValueError) as exc:
            error = f"results.json unreadable: {exc}"
    if (job_dir / "failed.json").is_file():
        try:
            error = str(json.loads((job_dir / "failed.json").read_text()).get("error", "failed"))
        except (OSError, ValueError):
            error = "failed (failed.json unreadable)"
    elif results is None and error is None:
        error = "no results.json (still running, killed, or failed before its first stage)"
    finished = isinstance(results, dict) and results.get("finished") is True
    status = "failed" if error is not None else "ok" if finished else "incomplete"
    if status == "incomplete":
        error = "not finished, no failed.json (still running, or killed, e.g. past a time limit)"
    job = Job(dir=job_dir, num=_job_num(job_dir), overrides=overrides, results=results, error=error, status=status)
    job.metrics = flatten(results) if isinstance(results, dict) else {}
    return job


def find_jobs(root: Path) -> list[Job]:
    if (root / ".hydra" / "overrides.yaml").is_file():  # a single run directory
        dirs = [root]
    else:
        dirs = sorted({p.parent.parent for p in root.rglob("overrides.yaml") if p.parent.name == ".hydra"})
    jobs = [read_job(d) for d in dirs]
    return sorted(jobs, key=lambda j: (j.num is None, j.num if j.num is not None else 0, str(j.dir)))


def swept_keys(root: Path, jobs: list[Job]) -> list[str]:
    """Keys that vary across jobs, or that the sweep's command line gave several values."""
    declared: list[str] = []
    if (root / "multirun.yaml").is_file():
        hydra_cfg = OmegaConf.load(root / "multirun.yaml").get("hydra", {})
        task = [str(line) for line in (OmegaConf.select(hydra_cfg, "overrides.task") or [])]
        declared = [key for key, _, sweep in _override_items(task) if sweep]
        params = OmegaConf.select(hydra_cfg, "sweeper.params") or {}
        declared += [str(key).lstrip("+~") for key in params]
    order: list[str] = []
    for job in jobs:
        order += [key for key in job.overrides if key not in order]
    order += [key for key in declared if key not in order]
    varying = {key for key in order if len({job.overrides.get(key) for job in jobs}) > 1}
    return [key for key in order if key in varying or key in declared]


def metric_columns(jobs: list[Job], spec: str | None) -> list[str]:
    known: list[str] = []
    for job in jobs:
        known += [key for key in job.metrics if key not in known]
    if spec is None:
        top = [key for key in known if "." not in key]
        if top:
            return top
        means = [key for key in known if key.rsplit(".", 1)[-1].endswith(("_mean", "loss"))]
        return means or known
    columns: list[str] = []
    for item in (part.strip() for part in spec.split(",")):
        if not item:
            continue
        matches = [key for key in known if fnmatchcase(key, item)] if any(c in item for c in "*?[") else (
            [item] if item in known or not known else []
        )
        if not matches:
            close = difflib.get_close_matches(item, known, n=3)
            hint = f"did you mean {' or '.join(close)}? " if close else ""
            shown = ", ".join(known[:8]) + (f", ... ({len(known)} in all)" if len(known) > 8 else "")
            raise PhaseRLError(f"metrics: no metric {item!r} in the jobs' results.json; {hint}known: {shown}")
        columns += [key for key in matches if key not in columns]
    return columns


# --- the table -------------------------------------------------------------------------


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        if math.isfinite(value) and value == int(value) and abs(value) < 1e15:
            return str(int(value))
        return f"{value:.4g}"
    return str(value)


def table_rows(jobs: list[Job], keys: list[str], metrics: list[str]) -> tuple[list[str], list[list[Any]]]:
    header = ["job", *keys, "status", *metrics]
    with_error = any(not job.ok for job in jobs)
    if with_error:
        header.append("error")
    rows = []
    for job in jobs:
        row: list[Any] = [job.num if job.num is not None else job.dir.name]
        row += [job.overrides.get(key) for key in keys]
        row.append(job.status)
        row += [job.metrics.get(metric) for metric in metrics]
        if with_error:
            row.append(job.error)
        rows.append(row)
    return header, rows


def markdown(header: list[str], rows: list[list[Any]]) -> str:
    def line(cells):
        return "| " + " | ".join(_cell(c).replace("|", "\\|").replace("\n", " ") for c in cells) + " |"

    return "\n".join([line(header), "| " + " | ".join("---" for _ in header) + " |", *map(line, rows)]) + "\n"


def csv_text(header: list[str], rows: list[list[Any]]) -> str:
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(header)
    writer.writerows([["" if c is None else repr(c) if isinstance(c, float) else c for c in row] for row in rows])
    return out.getvalue()


# --- the plot --------------------------------------------------------------------------


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("_") or "value"


def plot_series(jobs: list[Job], keys: list[str], metric: str, x: str) -> dict[str, dict[str, list[float]]]:
    """``{line label: {x value: [metric of each job there]}}``: one line for each combination of
    the swept keys other than ``x`` and ``seed``; the jobs of a point (the seeds) are averaged."""
    others = [key for key in keys if key not in (x, "seed")]
    lines: dict[str, dict[str, list[float]]] = {}
    for job in jobs:
        value = job.metrics.get(metric, math.nan)
        if not job.ok or x not in job.overrides or not math.isfinite(value):
            continue
        label = ", ".join(f"{key}={job.overrides.get(key, '')}" for key in others) or metric
        lines.setdefault(label, {}).setdefault(job.overrides[x], []).append(value)
    return lines


def plot_metric(root: Path, jobs: list[Job], keys: list[str], metric: str, x: str) -> Path | None:
    """Mean (± std over the seeds) of ``metric`` against ``x``, drawn to DIR/report_<metric>_vs_<x>.png."""
    lines = plot_series(jobs, keys, metric, x)
    if not lines:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    xs = list(dict.fromkeys(value for by_x in lines.values() for value in by_x))
    try:
        position = {value: float(value) for value in xs}
        ticks = None
    except ValueError:
        position = {value: float(i) for i, value in enumerate(xs)}
        ticks = xs

    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    repeated = False
    for label, by_x in lines.items():
        order = sorted(by_x, key=position.get)
        at = np.array([position[v] for v in order])
        mean = np.array([np.mean(by_x[v]) for v in order])
        std = np.array([np.std(by_x[v]) for v in order])
        repeated |= any(len(by_x[v]) > 1 for v in order)
        (handle,) = ax.plot(at, mean, marker="o", label=label)
        if any(len(by_x[v]) > 1 for v in order):
            ax.fill_between(at, mean - std, mean + std, color=handle.get_color(), alpha=0.2)
            for v in order:
                ax.scatter([position[v]] * len(by_x[v]), by_x[v], color=handle.get_color(), s=10, alpha=0.5)
    if ticks is not None:
        ax.set_xticks(range(len(ticks)), ticks)
    elif len(xs) <= 12:
        ax.set_xticks(sorted(position.values()), sorted(xs, key=position.get))
    ax.set_xlabel(x)
    ax.set_ylabel(metric)
    over = " over seeds" if "seed" in keys and x != "seed" else ""
    ax.set_title(f"{metric} vs {x}" + (f"\nmean ± std{over}" if repeated else ""), fontsize="medium")
    if len(lines) > 1:
        ax.legend(fontsize="small")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    path = root / f"report_{_safe(metric)}_vs_{_safe(x)}.png"
    try:
        return atomic_write(path, lambda handle: fig.savefig(handle, format="png", dpi=120))
    finally:
        plt.close(fig)


# --- the command -----------------------------------------------------------------------


def report(cfg: ReportConfig) -> str:
    """Write DIR/report.csv (and the plot); returns the markdown table and a summary line."""
    root = Path(cfg.dir)
    if not root.is_dir():
        raise PhaseRLError(f"{cfg.dir}: no such directory")
    cli.writable_folder("report.csv", root)  # before reading the jobs: nothing is done for nothing
    jobs = find_jobs(root)
    if not jobs:
        raise PhaseRLError(f"{cfg.dir}: no jobs in it (no */.hydra/overrides.yaml); is it a multirun directory?")
    keys = swept_keys(root, jobs)
    metrics = metric_columns(jobs, cfg.metrics)
    known = {key for job in jobs for key in job.metrics}
    if cfg.metric is not None and cfg.metric not in known:
        close = difflib.get_close_matches(cfg.metric, sorted(known), n=3)
        hint = f"did you mean {' or '.join(close)}?" if close else f"e.g. {', '.join(metrics[:6])}"
        raise PhaseRLError(f"metric={cfg.metric}: not a metric of the jobs' results.json; {hint}")
    override_keys = {key for job in jobs for key in job.overrides}
    if cfg.x is not None and cfg.x not in override_keys:
        raise PhaseRLError(f"x={cfg.x}: not an override of the jobs; swept: {', '.join(keys) or 'nothing'}")

    header, rows = table_rows(jobs, keys, metrics)
    atomic_write_text(root / "report.csv", csv_text(header, rows))
    written = [str(root / "report.csv")]
    notes = []
    if cfg.plot:
        metric = cfg.metric or (metrics[0] if metrics else None)
        x = cfg.x or next((key for key in keys if key != "seed"), keys[0] if keys else None)
        if metric is None or x is None:
            notes.append("no plot: " + ("no metric" if metric is None else "nothing swept"))
        else:
            path = plot_metric(root, jobs, keys, metric, x)
            if path is None:
                notes.append(f"no plot: no finished job has a value of {metric}")
            else:
                written.append(str(path))
    failed = sum(job.status == "failed" for job in jobs)
    incomplete = sum(job.status == "incomplete" for job in jobs)
    counts = f"{len(jobs)} jobs, {failed} failed" + (f", {incomplete} incomplete" if incomplete else "")
    summary = f"{counts}; wrote {', '.join(written)}" + "".join(f"; {n}" for n in notes)
    return markdown(header, rows) + "\n" + summary


def main(argv: list[str] | None = None) -> int:
    return cli.main(COMMAND, lambda args: report(parse(args)), argv)


if __name__ == "__main__":
    sys.exit(main())
