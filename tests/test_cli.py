"""The entry points as a user runs them: configs, errors, run directories."""

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.errors import ConfigCompositionException
from omegaconf.errors import ConfigKeyError, ValidationError

import phase_rl.config  # noqa: F401
from phase_rl.config import CONF_DIR

pytestmark = pytest.mark.slow  # the commands as subprocesses

SAMPLES = Path(__file__).resolve().parent / "data"  # copies of ../shared/samples
NEXUS = SAMPLES / "vicon_nexus_trajectories.csv"


def run(*args, cwd=None, timeout=300):
    return subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True, cwd=cwd, timeout=timeout)


def compose_config(*overrides):
    GlobalHydra.instance().clear()
    with initialize_config_dir(CONF_DIR, version_base="1.3"):
        return compose("config", overrides=list(overrides))


@pytest.mark.parametrize("experiment", sorted(p.stem for p in (Path(CONF_DIR) / "experiment").glob("*.yaml")))
def test_every_experiment_composes(experiment):
    cfg = compose_config(f"+experiment={experiment}")
    assert cfg.name and len(cfg.stages) >= 1


def test_misspelt_key_and_wrong_type_fail_at_compose():
    with pytest.raises((ConfigCompositionException, ConfigKeyError)):
        compose_config("model.hiden_size=64")
    with pytest.raises((ConfigCompositionException, ValidationError)):
        compose_config("model.hidden_size=many")


def test_misspelt_key_is_one_clear_line_from_the_command_line(tmp_path):
    result = run("phase_rl.train", "+experiment=ci_smoke", "model.hiden_size=64", f"hydra.run.dir={tmp_path}")
    assert result.returncode != 0
    assert "hiden_size" in result.stderr and "Traceback" not in result.stderr


def test_unknown_stage_is_refused_before_work(tmp_path):
    result = run("phase_rl.train", "stages=[estimator,typo]", f"hydra.run.dir={tmp_path}")
    assert result.returncode == 2
    assert "unknown stage 'typo'" in result.stderr and "Traceback" not in result.stderr


@pytest.mark.parametrize("override, key", [("model.features.scale=bogus", "model.features.scale"),
                                           ("model.features.handover_s=0", "model.features.handover_s"),
                                           ("model.features.handover_s=inf", "model.features.handover_s"),
                                           ("trainer.supervised.loss=l1", "trainer.supervised.loss"),
                                           ("trainer.supervised.init_checkpoint=missing.pt",
                                            "trainer.supervised.init_checkpoint"),
                                           ("trainer.supervised.init_checkpoint=shipped model.hidden_size=64",
                                            "trainer.supervised.init_checkpoint"),
                                           ("transforms.backend=compiled", "transforms.backend"),
                                           ("transforms.motion.noise_unit=inch", "transforms.motion.noise_unit"),
                                           ("trainer.dqn.phase_noise=-0.1", "trainer.dqn.phase_noise")])
def test_bad_config_value_is_refused_before_anything_is_written(tmp_path, override, key):
    result = run("phase_rl.train", "+experiment=ci_smoke", *override.split(), f"hydra.run.dir={tmp_path}")
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {key}:"), result.stderr
    assert not (tmp_path / "config.yaml").exists() and not (tmp_path / "results.json").exists()


def test_ci_smoke_runs_end_to_end(tmp_path):
    result = run("phase_rl.train", "+experiment=ci_smoke", f"hydra.run.dir={tmp_path}", "progress=false", timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.strip().splitlines()[-1] == f"run directory: {tmp_path}"
    results = json.loads((tmp_path / "results.json").read_text())
    assert np.isfinite(results["val_error_mean"]) and np.isfinite(results["test_error_mean"])
    assert set(results["buffer_errors"]) == {"20", "200"}
    for entry in results["buffer_details"].values():  # trajectories in the reversed orientation, counted
        assert 0 <= entry["reversed"] <= entry["lstm"]["n"] and entry["lstm"]["mean"] <= math.pi / 2
    assert (tmp_path / "config.yaml").is_file() and (tmp_path / "checkpoints" / "estimator.pt").is_file()
    assert (tmp_path / "figures" / "phase_estimate.png").is_file()
    for stage in results["stages"]:
        assert stage in ("estimator", "estimator_eval", "dqn", "dqn_eval", "closed_loop")


def test_estimate_writes_one_row_per_sample(tmp_path):
    out = tmp_path / "han1.csv"
    result = run("phase_rl.estimate", f"input={NEXUS}", f"output={out}", "marker=HAN1", "calibration.samples=100")
    assert result.returncode == 0, result.stderr
    assert str(out) in result.stdout and len(result.stdout.strip().splitlines()) == 1
    table = np.genfromtxt(out, delimiter=",", names=True)
    assert table.dtype.names == ("t", "phase", "valid") and len(table) == 600
    assert np.isnan(table["phase"][:100]).all() and np.isfinite(table["phase"][120:]).all()
    assert np.all(np.abs(table["phase"][120:]) <= np.pi)


def test_estimate_through_a_gap_keeps_going(tmp_path):
    """HAN2 of the Nexus sample has an occlusion: phases go on, flagged not valid."""
    out = tmp_path / "han2.csv"
    result = run("phase_rl.estimate", f"input={NEXUS}", f"output={out}", "marker=HAN2", "calibration.samples=100")
    assert result.returncode == 0, result.stderr
    table = np.genfromtxt(out, delimiter=",", names=True)
    assert np.isfinite(table["phase"][120:]).all()
    assert (table["valid"][250:262] == 0).all() and (table["valid"][300:] == 1).all()


@pytest.mark.parametrize(
    "args, message",
    [
        (["input=missing.csv", "output=o.csv"], "missing.csv: no such file"),
        ([f"input={NEXUS}", "output=o.csv", "marker=HAN9"], "HAN9"),
        ([f"input={NEXUS}", "output=o.csv", "marker=HAN1", "checkpoint=nope.pt"], "nope.pt"),
        ([f"input={NEXUS}", "output=o.csv", "marker=HAN1", "calibration.samples=700"], "shorter than the warm-up"),
        ([f"input={NEXUS}", "output=o.csv", "markr=HAN1"], "markr"),
        ([f"input={NEXUS}"], "output"),
    ],
)
def test_estimate_bad_input_is_one_line(tmp_path, args, message):
    result = run("phase_rl.estimate", *args, cwd=tmp_path)
    assert result.returncode == 2
    assert message in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "o.csv").exists() and not list(tmp_path.glob(".o.csv*"))
