"""A user's first hour with the commands: --help, and mistakes refused in one line before any work.

The in-process tests are fast (no torch for the argument errors). The subprocess tests (slow
tier) run an argument error as a user meets it: one line, exit 2, nothing left behind; how long
it takes, interpreter start included, is measured in tests/benchmarks/test_cli_latency.py.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import typing
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

from phase_rl import cli, estimate, export, launch, report, stream, train
from phase_rl.errors import PhaseRLError

SAMPLES = Path(__file__).resolve().parent / "data"
NEXUS = SAMPLES / "vicon_nexus_trajectories.csv"
COMMANDS = {"estimate": estimate, "stream": stream, "export": export, "report": report}


def leaf_keys(schema: type, prefix: str = "") -> list[str]:
    """Every leaf key of a config dataclass, found independently of phase_rl.cli."""
    hints = typing.get_type_hints(schema)
    out = []
    for f in dataclasses.fields(schema):
        if dataclasses.is_dataclass(hints[f.name]):
            out += leaf_keys(hints[f.name], f"{prefix}{f.name}.")
        else:
            out.append(prefix + f.name)
    return out


def one_error_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in err, err
    return lines[0]


def run(*args, cwd=None, timeout=120):
    return subprocess.run([sys.executable, "-m", *args], check=False, capture_output=True, text=True, cwd=cwd,
                          timeout=timeout)


# --------------------------------------------------------------------------- --help


@pytest.mark.parametrize("name", sorted(COMMANDS))
@pytest.mark.parametrize("flag", ["--help", "-h"])
def test_help_lists_every_key_with_its_meaning(name, flag, capsys):
    module = COMMANDS[name]
    assert module.main([flag]) == 0
    out, err = capsys.readouterr()
    assert err == ""
    schema = module.COMMAND.schema
    for key in leaf_keys(schema):
        line = next((line for line in out.splitlines() if line.split()[:1] == [key]), None)
        assert line is not None, f"{key} not listed"
    assert f"python -m phase_rl.{name}" in out and "examples:" in out
    assert len([line for line in out.splitlines() if line.startswith("  python -m phase_rl.") or "| python" in line]) >= 2
    assert "no such directory" not in out


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_key_declares_a_meaning(name):
    for key in cli.keys(COMMANDS[name].COMMAND.schema):
        assert key.help and "\n" not in key.help, key.name


def test_help_wins_over_other_arguments(capsys):
    assert report.main(["/no/such/dir", "--help"]) == 0
    assert estimate.main(["input=/no/such/file", "-h"]) == 0
    assert "no such" not in capsys.readouterr().out


def test_train_help_lists_experiments_stages_and_groups(capsys):
    assert train.main(["--help"]) == 0
    out = capsys.readouterr().out
    conf = Path(cli.CONF_DIR)
    listed = {line.split()[0] for line in out.splitlines() if line.startswith("  ") and line.split()}
    for experiment in (p.stem for p in (conf / "experiment").glob("*.yaml")):
        assert experiment in listed
    for stage in train.STAGES:
        assert stage in listed
    for group in {p.parent.relative_to(conf).as_posix() for p in conf.rglob("*.yaml")} - {".", "experiment"}:
        assert group in listed
    assert "--cfg job" in out and "--hydra-help" in out
    for name, line in {**launch.experiments(), **launch.stage_lines(train.STAGES)}.items():
        assert line and "\n" not in line and len(line) <= 110, (name, line)


# --------------------------------------------------------------------------- the shared parser


def test_string_values_are_taken_as_typed():
    cfg = report.parse(["/tmp", "metrics=*", "x=on"])
    assert cfg.metrics == "*" and cfg.x == "on" and cfg.dir == "/tmp"
    cfg = estimate.parse(["input=a.csv", "output=b.csv", "marker=123", "unit=null", "calibration.samples=null"])
    assert cfg.marker == "123" and cfg.unit is None and cfg.calibration.samples is None
    assert stream.parse(["source=stdin", "markers=[HAN1,WRI]"]).markers == ["HAN1", "WRI"]


@pytest.mark.parametrize(
    "argv, words",
    [
        (["input=a", "output=b", "markr=HAN1"], "markr: not a key of estimate; did you mean marker"),
        (["input=a", "output=b", "HAN1"], "'HAN1': expected key=value"),
        (["input=a"], "missing output=..."),
        (["input=a", "output=b", "calibration.samples=many"], "calibration.samples=many:"),
        (["input=a", "output=b", "calibration.samples=1"], "calibration.samples=1: must be >= 2"),
        (["input=a", "output=b", "rate=[100"], "rate=[100: not a value"),
    ],
)
def test_argument_errors_name_the_key(argv, words):
    with pytest.raises(PhaseRLError) as error:
        estimate.parse(argv)
    assert words in str(error.value) and "\n" not in str(error.value)


def test_report_glob_of_every_metric_as_docs_write_it(tmp_path, capsys):
    """``python -m phase_rl.report DIR 'metrics=*'`` (docs/sweeps.md) was a YAML scanner error."""
    for num, lr in enumerate(("0.001", "0.01")):
        job = tmp_path / str(num)
        (job / ".hydra").mkdir(parents=True)
        OmegaConf.save(OmegaConf.create([f"trainer.supervised.lr={lr}"]), job / ".hydra" / "overrides.yaml")
        results = {"val_error_mean": 0.1 + num, "sets": {"val": {"n": 4}}, "finished": True}
        (job / "results.json").write_text(json.dumps(results))
    assert report.main([str(tmp_path), "metrics=*", "plot=false"]) == 0
    header = capsys.readouterr().out.splitlines()[0]
    assert "val_error_mean" in header and "sets.val.n" in header


def test_export_formats_are_the_serving_backends():
    from phase_rl.serving.backends import FORMATS

    assert export.FORMATS == FORMATS


# --------------------------------------------------------------------------- checks before the work


def _estimate(tmp_path, *args):
    return estimate.main([f"input={NEXUS}", "marker=HAN1", *args])


def test_output_that_is_a_directory(tmp_path, capsys):
    assert _estimate(tmp_path, f"output={tmp_path}") == 2
    assert "is a directory" in one_error_line(capsys.readouterr().err)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("output", ["/proc/phases.csv", "/proc/self/phases.csv", "{file}/phases.csv"])
def test_output_that_cannot_be_written(tmp_path, capsys, output):
    (tmp_path / "file").write_text("")
    assert _estimate(tmp_path, "output=" + output.format(file=tmp_path / "file")) == 2
    line = one_error_line(capsys.readouterr().err)
    assert line.startswith("error: output=")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_output_on_a_read_only_file_system(tmp_path, capsys, monkeypatch):
    """(Tests run as root, for whom a chmod'ed folder stays writable: the probe's failure is simulated.)"""

    def read_only(*args, **kwargs):
        raise OSError(30, "Read-only file system")

    monkeypatch.setattr(cli.tempfile, "mkstemp", read_only)
    assert _estimate(tmp_path, f"output={tmp_path / 'out' / 'phases.csv'}") == 2
    assert "cannot write in" in one_error_line(capsys.readouterr().err)
    assert list(tmp_path.iterdir()) == []


def test_output_that_is_the_input(tmp_path, capsys):
    copy = tmp_path / "rec.csv"
    copy.write_bytes(NEXUS.read_bytes())
    assert estimate.main([f"input={copy}", f"output={copy}", "marker=HAN1"]) == 2
    assert "is the input file" in one_error_line(capsys.readouterr().err)
    assert copy.read_bytes() == NEXUS.read_bytes()


def test_input_that_is_a_directory_without_recordings(tmp_path, capsys):
    assert estimate.main([f"input={tmp_path}", f"output={tmp_path / 'o.csv'}"]) == 2
    assert one_error_line(capsys.readouterr().err) == f"error: input={tmp_path}: no recording (.csv, .c3d, .npz) in this folder"
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "module, argv, blocked, extra",
    [
        (export, ["format=onnx", "output={tmp}/step.onnx"], "onnxscript", "export"),
        (export, ["format=onnx", "output={tmp}/step.onnx"], "onnx", "export"),
        (stream, ["source=lsl"], "pylsl", "stream"),
        (stream, ["source=stdin", "backend=onnxruntime"], "onnxruntime", "export"),
        (estimate, ["input={tmp}/walk.c3d", "output={tmp}/walk.csv"], "ezc3d", "c3d"),
    ],
)
def test_missing_extra_is_one_line_naming_it(tmp_path, capsys, monkeypatch, module, argv, blocked, extra):
    (tmp_path / "walk.c3d").write_bytes(b"")
    monkeypatch.setitem(sys.modules, blocked, None)  # as a failed import leaves it: `import x` raises
    before = sorted(tmp_path.iterdir())
    assert module.main([arg.format(tmp=tmp_path) for arg in argv]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert blocked in line and f'pip install "phase_rl[{extra}]"' in line
    assert sorted(tmp_path.iterdir()) == before


def test_missing_checkpoint_is_refused_before_torch(tmp_path, capsys):
    assert _estimate(tmp_path, f"output={tmp_path / 'o.csv'}", f"checkpoint={tmp_path / 'no.pt'}") == 2
    assert "checkpoint not found" in one_error_line(capsys.readouterr().err)


# --------------------------------------------------------------------------- train, before Hydra


@pytest.mark.parametrize(
    "overrides, words",
    [
        (["+experiment=nope"], "+experiment=nope: no experiment 'nope'"),
        (["+experiment=ci_smok"], "did you mean ci_smoke?"),
        (["env=group3"], "env=group3: no env 'group3'"),
        (["stages=[estimator,typo]"], "stages: unknown stage 'typo'"),
        (["model.hidden_size=["], "model.hidden_size=[:"),
        (["seed=1,2"], "seed=1,2: several values are a sweep: add -m"),
    ],
)
def test_train_overrides_checked_without_the_schema(overrides, words):
    with pytest.raises(PhaseRLError) as error:
        launch.check_overrides(overrides, train.STAGES)
    assert words in str(error.value) and "\n" not in str(error.value)


def test_train_unknown_flag_is_one_line(capsys):
    assert train.main(["+experiment=ci_smoke", "--verbose"]) == 2
    assert "--verbose: not an option of train" in one_error_line(capsys.readouterr().err)


def test_train_overrides_that_are_fine_pass():
    launch.check_overrides(
        ["+experiment=ci_smoke", "env=group2", "stages=[estimator_eval]", "hydra/launcher=joblib", "~trainer.dqn"],
        train.STAGES,
    )


# --------------------------------------------------------------------------- as a user runs them


@pytest.mark.slow
@pytest.mark.parametrize(
    "command, argv, words",
    [
        ("estimate", ["input={tmp}", "output={tmp}/o.csv"], "no recording (.csv, .c3d, .npz) in this folder"),
        ("estimate", ["input=" + str(NEXUS), "output={tmp}"], "is a directory"),
        ("estimate", ["input=" + str(NEXUS), "output=/proc/o.csv"], "cannot write in /proc"),
        ("estimate", ["input=" + str(NEXUS), "output={tmp}/o.csv", "markr=HAN1"], "markr"),
        ("export", ["output={tmp}"], "is a directory"),
        ("export", ["format=tflite", "output={tmp}/o.onnx"], "format=tflite"),
        ("stream", ["source=stdin", "backend=tpu"], "backend=tpu"),
        ("stream", [], "missing source="),
        ("report", ["{tmp}/none"], "no such directory"),
        ("report", ["{tmp}", "metrcs=a"], "metrcs"),
    ],
)
def test_argument_error_as_a_user_meets_it(tmp_path, command, argv, words):
    (tmp_path / "keep").write_text("")
    result = run(f"phase_rl.{command}", *[a.format(tmp=tmp_path) for a in argv], cwd=tmp_path)
    assert result.returncode == 2
    assert words in one_error_line(result.stderr) and result.stdout == ""
    assert [p.name for p in tmp_path.iterdir()] == ["keep"]


@pytest.mark.slow
@pytest.mark.parametrize(
    "overrides, words",
    [
        (["+experiment=nope"], "no experiment 'nope'"),
        (["+experiment=ci_smoke", "stages=[estimator,typo]"], "unknown stage 'typo'"),
        (["model.hidden_size=["], "model.hidden_size=["),
    ],
)
def test_train_error_before_the_work(tmp_path, overrides, words):
    run_dir = tmp_path / "run"
    result = run("phase_rl.train", *overrides, f"hydra.run.dir={run_dir}", cwd=tmp_path)
    assert result.returncode == 2 and words in one_error_line(result.stderr)
    assert not run_dir.exists() and list(tmp_path.iterdir()) == []


@pytest.mark.slow
@pytest.mark.parametrize(
    "overrides, words",
    [
        (["model.hiden_size=64"], "model.hiden_size: Key 'hiden_size' not in 'EstimatorConfig'; did you mean hidden_size?"),
        (["model.hidden_size=many"], "model.hidden_size:"),
        (["+experiment=ci_smoke", "model.features.scale=bogus"], "model.features.scale:"),
    ],
)
def test_train_compose_error_is_one_line_and_leaves_no_run_directory(tmp_path, overrides, words):
    run_dir = tmp_path / "run"
    result = run("phase_rl.train", *overrides, f"hydra.run.dir={run_dir}", cwd=tmp_path, timeout=300)
    assert result.returncode == 2 and words in one_error_line(result.stderr)
    assert not run_dir.exists() and list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------- say what was done


def _npz(path: Path, rate: float, seconds: float, scale: float = 1.0, **keys) -> Path:
    t = np.arange(int(rate * seconds)) / rate
    positions = np.stack([0.15 * np.cos(2 * np.pi * 0.8 * t), 0.02 * np.sin(2 * np.pi * 0.8 * t), 1.0 + 0 * t], 1)
    np.savez(path, positions=positions * scale, rate=rate, **keys)
    return path


def test_summary_says_resampled_unit_assumed_and_folder_created(tmp_path, capsys):
    source = _npz(tmp_path / "walk.npz", 250.0, 4.0)
    out = tmp_path / "new" / "walk.csv"
    assert estimate.main([f"input={source}", f"output={out}"]) == 0
    summary = capsys.readouterr().out.strip()
    assert len(summary.splitlines()) == 1
    assert "resampled 250 Hz -> 100 Hz" in summary
    assert "unit m assumed" in summary and f"created folder {out.parent}" in summary
    assert len(np.genfromtxt(out, delimiter=",", names=True)) == 1000


def test_summary_names_the_markers_not_read(tmp_path, capsys):
    assert _estimate(tmp_path, f"output={tmp_path / 'o.csv'}", "calibration.samples=100") == 0
    assert "2 other markers not read (SHO1, HAN2" in capsys.readouterr().out


def test_npz_in_mm_read_as_metres_is_refused_naming_unit(tmp_path, capsys):
    source = _npz(tmp_path / "mm.npz", 100.0, 4.0, scale=1000.0)
    assert estimate.main([f"input={source}", f"output={tmp_path / 'o.csv'}"]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert "mm.npz" in line and "pass unit=mm" in line
    assert not (tmp_path / "o.csv").exists()


def test_recording_too_short_names_the_file(tmp_path, capsys):
    source = _npz(tmp_path / "short.npz", 100.0, 1.0, unit="m")
    assert estimate.main([f"input={source}", f"output={tmp_path / 'o.csv'}"]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert "short.npz" in line and "too short" in line
    assert not (tmp_path / "o.csv").exists()
