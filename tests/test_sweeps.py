"""Sweeps (``python -m phase_rl.train -m ...``) with each launcher, and ``phase_rl.report``.

The jobs are ci_smoke cut to the bone (docs/sweeps.md gives the wall times measured).
"""

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

from phase_rl import report as report_module

pytestmark = pytest.mark.slow  # sweeps of real jobs

# ci_smoke (tiny data, 1 epoch) made as small as it goes, and its estimator stages only (the
# whole pipeline is tests/test_cli.py's): every job still trains and evaluates an estimator.
# The job directories are named after these overrides: they must stay under 255 characters.
TINY = [
    "+experiment=ci_smoke",
    "stages=[estimator,estimator_eval]",
    "trainer.supervised.windows_per_epoch=200",
    "trainer.evaluation.buffer_samples=[20]",
    "trainer.evaluation.baselines=[phase_portrait]",
    "progress=false",
]
ESTIMATOR_ONLY = ["+experiment=ci_smoke", "stages=[estimator]", "trainer.supervised.windows_per_epoch=200", "progress=false"]


def run(*args, timeout=600, env=None):
    return subprocess.run(
        [sys.executable, "-m", *args], capture_output=True, text=True, timeout=timeout, env=env
    )


def sweep(sweep_dir, *overrides, **kwargs):
    return run("phase_rl.train", "-m", *overrides, f"hydra.sweep.dir={sweep_dir}", **kwargs)


def job_dirs(sweep_dir: Path) -> list[Path]:
    return sorted(p.parent for p in sweep_dir.glob("*/.hydra"))


def job_overrides(job_dir: Path) -> list[str]:
    return list(OmegaConf.load(job_dir / ".hydra" / "overrides.yaml"))


@pytest.fixture(scope="module")
def basic_sweep(tmp_path_factory):
    """2 x 2 jobs of the whole ci_smoke pipeline, one after the other (basic launcher)."""
    sweep_dir = tmp_path_factory.mktemp("basic")
    result = sweep(sweep_dir, *TINY, "model.hidden_size=8,16", "seed=0,1")
    assert result.returncode == 0, result.stderr[-3000:]
    return sweep_dir, result


@pytest.fixture(scope="module")
def joblib_sweep(tmp_path_factory):
    """2 x 2 estimator-only jobs, two at a time (joblib launcher)."""
    sweep_dir = tmp_path_factory.mktemp("joblib")
    result = sweep(
        sweep_dir, *ESTIMATOR_ONLY, "hydra/launcher=joblib", "hydra.launcher.n_jobs=2",
        "model.hidden_size=8,16", "seed=0,1",
    )
    assert result.returncode == 0, result.stderr[-3000:]
    return sweep_dir, result


def test_basic_sweep_runs_every_job_in_its_own_directory(basic_sweep):
    sweep_dir, result = basic_sweep
    jobs = job_dirs(sweep_dir)
    assert len(jobs) == 4 and len({job.name for job in jobs}) == 4
    combos = set()
    for job in jobs:
        overrides = dict(line.split("=", 1) for line in job_overrides(job))
        combos.add((overrides["model.hidden_size"], overrides["seed"]))
        assert job.name.isdigit()  # hydra.sweep.subdir: jobs are named by number
        results = json.loads((job / "results.json").read_text())
        assert np.isfinite(results["val_error_mean"]) and np.isfinite(results["test_error_mean"])
        assert results["finished"] is True and (job / "checkpoints" / "estimator.pt").is_file()
        assert OmegaConf.load(job / "config.yaml").model.hidden_size == int(overrides["model.hidden_size"])
    assert combos == {("8", "0"), ("8", "1"), ("16", "0"), ("16", "1")}
    assert sum(line.startswith("run directory: ") for line in result.stdout.splitlines()) == 4


def test_report_tables_plots_and_writes_csv(basic_sweep):
    sweep_dir, _ = basic_sweep
    result = run("phase_rl.report", str(sweep_dir))
    assert result.returncode == 0, result.stderr
    lines = result.stdout.strip().splitlines()
    header = [cell.strip() for cell in lines[0].strip("|").split("|")]
    assert header[:4] == ["job", "model.hidden_size", "seed", "status"]
    assert {"val_error_mean", "test_error_mean"} <= set(header)
    rows = [line for line in lines[2:] if line.startswith("|")]
    assert len(rows) == 4 and all("| ok |" in row for row in rows)
    table = list(csv.DictReader((sweep_dir / "report.csv").open()))
    assert len(table) == 4 and all(np.isfinite(float(row["val_error_mean"])) for row in table)
    assert [row["job"] for row in table] == ["0", "1", "2", "3"]
    assert (sweep_dir / f"report_{header[4]}_vs_model.hidden_size.png").stat().st_size > 0

    picked = run(
        "phase_rl.report", str(sweep_dir), "metrics=val_error_mean,buffer_errors.*", "x=seed", "metric=val_error_mean"
    )
    assert picked.returncode == 0, picked.stderr
    header = "| job | model.hidden_size | seed | status | val_error_mean | buffer_errors.20 |"
    assert picked.stdout.splitlines()[0] == header
    assert (sweep_dir / "report_val_error_mean_vs_seed.png").is_file()


def test_joblib_sweep_runs_every_job(joblib_sweep):
    sweep_dir, result = joblib_sweep
    assert "Joblib.Parallel(n_jobs=2" in result.stdout + result.stderr
    jobs = job_dirs(sweep_dir)
    assert len(jobs) == 4
    for job in jobs:
        results = json.loads((job / "results.json").read_text())
        assert np.isfinite(results["estimator_training"]["best_val_loss"])
    out = run("phase_rl.report", str(sweep_dir))
    assert out.returncode == 0, out.stderr
    assert sum(line.startswith("| ") and "| ok |" in line for line in out.stdout.splitlines()) == 4
    assert (sweep_dir / "report.csv").is_file()
    assert (sweep_dir / "report_estimator_training.best_val_loss_vs_model.hidden_size.png").is_file()


def test_submitit_local_runs_a_job(tmp_path):
    result = sweep(tmp_path, *ESTIMATOR_ONLY, "hydra/launcher=submitit_local")
    assert result.returncode == 0, result.stderr[-3000:]
    (job,) = job_dirs(tmp_path)
    assert np.isfinite(json.loads((job / "results.json").read_text())["estimator_training"]["best_val_loss"])
    assert list((tmp_path / ".submitit").glob("*/*_log.out"))  # the job's own stdout


def test_slurm_launcher_config_reaches_sbatch(tmp_path):
    """conf/hydra/launcher/slurm.yaml as sbatch sees it (a stand-in sbatch keeps the script)."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "sbatch").write_text('#!/bin/sh\ncp "$1" "$SBATCH_COPY"\necho "sbatch: no Slurm here" >&2\nexit 1\n')
    (bin_dir / "srun").write_text("#!/bin/sh\nexit 1\n")
    for tool in ("sbatch", "srun"):
        (bin_dir / tool).chmod(0o755)
    script = tmp_path / "job.sbatch"
    env = {**os.environ, "PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}", "SBATCH_COPY": str(script)}
    result = sweep(
        tmp_path / "sweep", *ESTIMATOR_ONLY, "hydra/launcher=slurm", "hydra.launcher.partition=cpu", "threads=4",
        "seed=0,1,2", env=env,
    )
    assert result.returncode != 0 and "no Slurm here" in result.stderr
    text = script.read_text()
    flags = ("--partition=cpu", "--cpus-per-task=4", "--time=240", "--mem=8GB", "--array=0-2%", "--job-name=phase_rl_ci_smoke")
    for flag in flags:
        assert f"#SBATCH {flag}" in text, text
    assert "gpus" not in text


def test_a_failing_job_is_reported_and_the_sweep_goes_on(tmp_path):
    """Job 0 fails in its stage (a checkpoint that is not there), job 1 has no stage to run."""
    result = sweep(tmp_path, "stages=[estimator_eval],[]", "trainer.evaluation.checkpoint=missing.pt", "data=tiny",
                   "progress=false")
    assert result.returncode == 0, result.stderr[-3000:]
    failures = [line for line in result.stderr.splitlines() if " failed: " in line]
    assert failures == [
        "job 0 (stages=[estimator_eval] trainer.evaluation.checkpoint=missing.pt data=tiny progress=False) "
        "failed: missing.pt: estimator checkpoint not found"
    ]
    assert "Traceback" not in result.stderr
    failed, finished = job_dirs(tmp_path)
    failure = json.loads((failed / "failed.json").read_text())
    assert failure["overrides"][0] == "stages=[estimator_eval]" and "missing.pt" in failure["error"]
    assert "finished" not in json.loads((failed / "results.json").read_text())  # it stopped in its stage
    assert json.loads((finished / "results.json").read_text())["finished"] is True

    out = run("phase_rl.report", str(tmp_path))
    assert out.returncode == 0, out.stderr
    assert "| failed | missing.pt: estimator checkpoint not found" in out.stdout
    assert "| ok |" in out.stdout and "2 jobs, 1 failed" in out.stdout
    rows = list(csv.DictReader((tmp_path / "report.csv").open()))
    assert [row["status"] for row in rows] == ["failed", "ok"] and "missing.pt" in rows[0]["error"]


def test_a_bad_override_type_stops_the_sweep_before_any_job(tmp_path):
    """Hydra composes every job of a batch before launching any: nothing runs, one message."""
    result = sweep(tmp_path, "stages=[]", "model.hidden_size=8,oops")
    assert result.returncode != 0
    assert "model.hidden_size=oops" in result.stderr and "Traceback" not in result.stderr
    assert job_dirs(tmp_path) == []


@pytest.mark.parametrize(
    "args, message",
    [
        (["{missing}"], "no such directory"),
        (["{empty}"], "no jobs in it"),
        ([], "missing DIR"),
        (["{empty}", "metrcs=a"], "metrcs"),
        (["{empty}", "{empty}"], "one DIR only"),
    ],
)
def test_report_bad_input_is_one_line(tmp_path, capsys, args, message):
    (tmp_path / "empty").mkdir()
    paths = {"missing": tmp_path / "missing", "empty": tmp_path / "empty"}
    assert report_module.main([arg.format(**paths) for arg in args]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1 and err.startswith("error: ")


def test_report_unknown_metric_is_named(basic_sweep, capsys):
    sweep_dir, _ = basic_sweep
    assert report_module.main([str(sweep_dir), "metrics=val_eror_mean"]) == 2
    err = capsys.readouterr().err
    assert "val_eror_mean" in err and "val_error_mean" in err and len(err.strip().splitlines()) == 1


def fake_sweep(root: Path) -> Path:
    """A multirun directory as the launchers leave it: 2 x 2 x 2 jobs, job 3 killed (no results)
    and job 6 killed late (results.json not finished)."""
    num = 0
    for hidden in (8, 16):
        for lr in ("0.001", "0.01"):
            for seed in (0, 1):
                job = root / f"{num}_job"
                (job / ".hydra").mkdir(parents=True)
                overrides = [
                    "+experiment=estimator", f"model.hidden_size={hidden}", f"trainer.supervised.lr={lr}", f"seed={seed}"
                ]
                OmegaConf.save(OmegaConf.create(overrides), job / ".hydra" / "overrides.yaml")
                OmegaConf.save(OmegaConf.create({"hydra": {"job": {"num": num}}}), job / ".hydra" / "hydra.yaml")
                if num != 3:
                    error = hidden / 100 + float(lr) * 10 + seed / 1000
                    results = {"name": "estimator", "val_error_mean": error, "sets": {"val": {"lstm": {"n": 4}}}}
                    results["finished"] = num != 6  # job 6: killed in its last stage
                    (job / "results.json").write_text(json.dumps(results))
                num += 1
    return root


def test_report_lines_per_other_key_mean_over_seeds(tmp_path):
    root = fake_sweep(tmp_path)
    jobs = report_module.find_jobs(root)
    keys = report_module.swept_keys(root, jobs)
    assert keys == ["model.hidden_size", "trainer.supervised.lr", "seed"]
    assert report_module.metric_columns(jobs, None) == ["val_error_mean"]
    lines = report_module.plot_series(jobs, keys, "val_error_mean", "model.hidden_size")
    assert set(lines) == {"trainer.supervised.lr=0.001", "trainer.supervised.lr=0.01"}
    assert lines["trainer.supervised.lr=0.001"]["8"] == pytest.approx([0.09, 0.091])
    assert lines["trainer.supervised.lr=0.01"]["8"] == pytest.approx([0.18])  # job 3 (seed 1) was killed
    assert lines["trainer.supervised.lr=0.01"]["16"] == pytest.approx([0.261])  # job 6 (seed 0) too

    out = report_module.report(report_module.ReportConfig(dir=str(root)))
    rows = [line for line in out.splitlines() if line.startswith("| ") and "job" not in line and "---" not in line]
    assert len(rows) == 8 and rows[3].startswith("| 3 | 8 | 0.01 | 1 | failed |  | no results.json")
    assert rows[6].startswith("| 6 | 16 | 0.01 | 0 | incomplete | 0.26 | not finished")
    assert "8 jobs, 1 failed, 1 incomplete" in out.splitlines()[-1]
    assert (root / "report_val_error_mean_vs_model.hidden_size.png").is_file()
    table = list(csv.DictReader((root / "report.csv").open()))
    assert [row["status"] for row in table].count("ok") == 6
    assert float(table[0]["val_error_mean"]) == pytest.approx(0.09)
