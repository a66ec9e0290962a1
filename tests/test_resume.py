"""resume=true: a training run killed midway continues from its last training state.

The end-to-end tests really kill ``python -m phase_rl.train`` with SIGKILL once its training
state is past a point, resume it in the same run directory, and compare with a run that was
never interrupted: the supervised estimator bit for bit, the single-process DQN bit for bit
(the tolerance of docs/dqn.md, "Resuming training").
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from helpers import composed

from phase_rl.errors import CheckpointError
from phase_rl.train import run_stages
from phase_rl.trainers.checkpointing import (
    capture_rng,
    check_config,
    config_sections,
    load_training_state,
    restore_rng,
    save_training_state,
)

pytestmark = pytest.mark.slow  # kill-and-resume trainings

torch.set_num_threads(1)

SUPERVISED = [
    "stages=[estimator]",
    "data=tiny",
    "trainer.supervised.epochs=2",
    "trainer.supervised.batch_size=32",
    "trainer.supervised.windows_per_epoch=3200",  # 100 steps per epoch
    "trainer.supervised.sequence_length=30",
    "trainer.supervised.validation_windows=256",
    "trainer.supervised.save_every=5",
    "trainer.supervised.log_every=3",
    "progress=false",
]
SUPERVISED_STEPS = 200

DQN = [
    "+experiment=dqn_group1",
    "stages=[dqn]",
    "trainer.dqn.total_frames=9600",  # 12 collections of 8 envs x 100 samples
    "trainer.dqn.frames_per_batch=800",
    "trainer.dqn.num_envs=8",
    "trainer.dqn.init_random_frames=1600",
    "trainer.dqn.annealing_frames=4800",
    "trainer.dqn.buffer_size=5000",
    "trainer.dqn.log_every=1",
    "trainer.dqn.eval_every_frames=3200",
    "trainer.dqn.eval_trials=2",
    "trainer.dqn.eval_duration_s=1.0",
    "trainer.dqn.save_every_frames=800",
    "env.episode_length_s=1.5",  # episodes end inside collections: states are saved mid-episode
    "progress=false",
]


def train(run_dir: Path, *overrides: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "phase_rl.train", *overrides, f"hydra.run.dir={run_dir}"],
                          capture_output=True, text=True, timeout=300)


def kill_midway(run_dir: Path, overrides: list[str], state: Path, reached) -> dict:
    """Start a run, SIGKILL it once its training state's progress satisfies ``reached``;
    returns the progress of the state it leaves behind."""
    process = subprocess.Popen([sys.executable, "-m", "phase_rl.train", *overrides, f"hydra.run.dir={run_dir}"],
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    seen, deadline = None, time.monotonic() + 240
    try:
        while process.poll() is None and time.monotonic() < deadline:
            if state.is_file() and state.stat().st_mtime_ns != seen:
                seen = state.stat().st_mtime_ns
                if reached(load_training_state(state)["progress"]):
                    process.send_signal(signal.SIGKILL)
                    break
            time.sleep(0.005)
    finally:
        if process.poll() is None and time.monotonic() >= deadline:
            process.kill()
        _, stderr = process.communicate(timeout=60)
    assert process.returncode == -signal.SIGKILL, f"not killed midway (rc {process.returncode}): {stderr[-2000:]}"
    return load_training_state(state)["progress"]


def results(run_dir: Path) -> dict:
    return json.loads((run_dir / "results.json").read_text())


def scalar_logs(run_dir: Path, skip: tuple[str, ...] = ()) -> dict[str, str]:
    root = run_dir / "logs"
    return {str(p.relative_to(root)): p.read_text() for p in sorted(root.rglob("*.csv")) if p.stem not in skip}


# ---------------------------------------------------------------------- supervised
@pytest.fixture(scope="module")
def uninterrupted_estimator(tmp_path_factory) -> Path:
    run_dir = tmp_path_factory.mktemp("estimator_whole")
    result = train(run_dir, *SUPERVISED)
    assert result.returncode == 0, result.stderr[-2000:]
    return run_dir


def test_killed_estimator_training_resumes_bit_for_bit(uninterrupted_estimator, tmp_path):
    state = tmp_path / "checkpoints" / "training_state.pt"
    left = kill_midway(tmp_path, SUPERVISED, state, lambda p: p["epoch"] == 0 and p["step_in_epoch"] >= 20)
    assert 0 < left["step"] < SUPERVISED_STEPS and left["step_in_epoch"] > 0  # killed inside the first epoch

    result = train(tmp_path, *SUPERVISED, "resume=true")
    assert result.returncode == 0, result.stderr[-2000:]
    whole, resumed = results(uninterrupted_estimator)["estimator_training"], results(tmp_path)["estimator_training"]
    assert resumed["resumed_from_step"] == left["step"]
    assert resumed["history"] == whole["history"] and len(whole["history"]) == 2
    assert resumed["best_val_loss"] == whole["best_val_loss"]
    a = torch.load(uninterrupted_estimator / "checkpoints" / "estimator.pt", weights_only=False)
    b = torch.load(tmp_path / "checkpoints" / "estimator.pt", weights_only=False)
    assert a["info"] == b["info"] and a["state_dict"].keys() == b["state_dict"].keys()
    for key in a["state_dict"]:
        assert torch.equal(a["state_dict"][key], b["state_dict"][key]), key
    assert scalar_logs(tmp_path) == scalar_logs(uninterrupted_estimator)  # no row twice, none missing
    assert not list(state.parent.glob("*.tmp"))
    assert results(tmp_path)["finished"] is True


def test_resume_refuses_a_state_of_another_config(uninterrupted_estimator, tmp_path):
    import shutil

    shutil.copytree(uninterrupted_estimator, tmp_path, dirs_exist_ok=True)
    cfg = composed(*SUPERVISED, "resume=true", "trainer.supervised.lr=0.01")
    with pytest.raises(CheckpointError, match=r"training_state\.pt: saved with trainer\.supervised\.lr=0\.001"):
        run_stages(cfg, tmp_path)
    # where to save and how often may change; a finished state trains no more
    cfg = composed(*SUPERVISED, "resume=true", "trainer.supervised.save_every=7")
    run = run_stages(cfg, tmp_path)
    whole = results(uninterrupted_estimator)["estimator_training"]
    assert run.results["estimator_training"]["history"] == whole["history"]
    assert run.results["estimator_training"]["resumed_from_step"] == SUPERVISED_STEPS


# ---------------------------------------------------------------------- DQN
@pytest.mark.parametrize("noise", [[], ["trainer.dqn.phase_noise=0.1"]], ids=["exact", "phase_noise"])
def test_killed_dqn_training_resumes_within_the_documented_tolerance(tmp_path, noise):
    """... also with PhaseNoise in the training env (its generator is part of the state)."""
    whole_dir, killed_dir = tmp_path / "whole", tmp_path / "killed"
    overrides = [*DQN, *noise]
    result = train(whole_dir, *overrides)
    assert result.returncode == 0, result.stderr[-2000:]
    state = killed_dir / "dqn" / "training_state_group1.pt"
    # past the first validation (the best agent so far is part of the state), mid-episode
    left = kill_midway(killed_dir, overrides, state, lambda p: p["frames"] >= 4000)
    assert 4000 <= left["frames"] < 9600 and left["best"]["frames"] == 3200

    result = train(killed_dir, *overrides, "resume=true")
    assert result.returncode == 0, result.stderr[-2000:]
    whole, resumed = results(whole_dir)["dqn"]["group1"], results(killed_dir)["dqn"]["group1"]
    for key in ("frames", "decisions", "updates", "saved_at_frames"):
        assert resumed[key] == whole[key], key
    # the tolerance of docs/dqn.md for one collector process: none, bit for bit
    assert resumed["validation_r_mean"] == whole["validation_r_mean"]
    assert resumed["final_train_r_mean"] == whole["final_train_r_mean"]
    a = torch.load(whole_dir / "dqn" / "agent_group1.pt", weights_only=True)["state_dict"]
    b = torch.load(killed_dir / "dqn" / "agent_group1.pt", weights_only=True)["state_dict"]
    for key in a:
        assert torch.equal(a[key], b[key]), key
    # every logged row the same (the init random frames were not collected again: the
    # updates count per collection would differ), none twice
    assert scalar_logs(killed_dir, skip=("fps",)) == scalar_logs(whole_dir, skip=("fps",))


# ---------------------------------------------------------------------- errors and the file
def test_resume_without_a_training_state_is_one_line_and_exit_2(tmp_path):
    result = train(tmp_path, "stages=[estimator,estimator_eval]", "data=tiny", "resume=true")
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert lines[-1].startswith(f"error: resume=true: no training state in {tmp_path}/checkpoints/training_state.pt")
    assert "Traceback" not in result.stderr


def test_resume_of_stages_without_training_is_refused(tmp_path):
    from phase_rl.errors import PhaseRLError

    with pytest.raises(PhaseRLError, match="resume=true: stages"):
        run_stages(composed("stages=[estimator_eval]", "resume=true"), tmp_path)


def test_atomic_save_leaves_no_temp_file_and_roundtrips(tmp_path):
    path = tmp_path / "sub" / "state.pt"
    (tmp_path / "sub").mkdir()
    stale = tmp_path / "sub" / ".state.pt.abc123.tmp"  # left by a writer killed mid-write
    stale.write_bytes(b"half a file")
    save_training_state(path, {"step": 3, "weights": torch.arange(4.0)})
    assert sorted(p.name for p in path.parent.iterdir()) == ["state.pt"]
    state = load_training_state(path)
    assert state["step"] == 3 and torch.equal(state["weights"], torch.arange(4.0))

    with pytest.raises(Exception):  # a failed save keeps the previous state, and no temp file
        save_training_state(path, {"step": 4, "unpicklable": lambda: None})
    assert sorted(p.name for p in path.parent.iterdir()) == ["state.pt"]
    assert load_training_state(path)["step"] == 3


def test_missing_corrupt_or_foreign_state_is_a_checkpoint_error(tmp_path):
    with pytest.raises(CheckpointError, match="missing.pt: training state not found"):
        load_training_state(tmp_path / "missing.pt")
    path = save_training_state(tmp_path / "state.pt", {"step": 1, "weights": torch.randn(1000)})
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(path.read_bytes()[:500])
    with pytest.raises(CheckpointError, match=r"truncated\.pt: not a readable training state") as error:
        load_training_state(truncated)
    assert "\n" not in str(error.value)
    (tmp_path / "junk.pt").write_text("not a checkpoint")
    with pytest.raises(CheckpointError, match="junk.pt"):
        load_training_state(tmp_path / "junk.pt")
    torch.save({"step": 1}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="foreign.pt: not a phase_rl training state"):
        load_training_state(tmp_path / "foreign.pt")


def test_rng_states_roundtrip():
    import random

    import numpy as np

    generator = torch.Generator().manual_seed(5)
    state = capture_rng({"g": generator})
    first = (torch.rand(3), random.random(), np.random.rand(), torch.rand(3, generator=generator))
    restore_rng(state, {"g": generator})
    second = (torch.rand(3), random.random(), np.random.rand(), torch.rand(3, generator=generator))
    assert torch.equal(first[0], second[0]) and first[1:3] == second[1:3] and torch.equal(first[3], second[3])


def test_config_check_names_the_first_differing_key(tmp_path):
    cfg = composed("trainer.dqn.gamma=0.95")
    saved = config_sections(cfg, ["seed", "env", "trainer.dqn"])
    check_config(tmp_path / "s.pt", saved, composed("trainer.dqn.gamma=0.95", "trainer.dqn.save_every_frames=1"))
    first_key = r"s\.pt: saved with trainer\.dqn\.gamma=0\.95, .* has trainer\.dqn\.gamma=0\.9;"
    with pytest.raises(CheckpointError, match=first_key):
        check_config(tmp_path / "s.pt", saved, composed())
    with pytest.raises(CheckpointError, match=r"saved with seed=0.*seed=1"):
        check_config(tmp_path / "s.pt", saved, composed("trainer.dqn.gamma=0.95", "seed=1"))


def test_an_option_added_after_the_state_was_saved_resumes_where_it_is_off(tmp_path):
    from omegaconf import OmegaConf

    from phase_rl.trainers.checkpointing import ABSENT, check_config, first_difference

    saved = {"model": {"features": {"scale": "adaptive"}}}
    off = {"model": {"features": {"scale": "adaptive", "harmonic_centre": False, "handover_s": None}}}
    assert first_difference(saved, off, "") is None  # what the code did before the option existed
    on = {"model": {"features": {"scale": "adaptive", "harmonic_centre": True}}}
    assert first_difference(saved, on, "") == ("model.features.harmonic_centre", ABSENT, True)
    assert first_difference(on, saved, "") == ("model.features.harmonic_centre", True, ABSENT)
    check_config(tmp_path / "s.pt", saved, OmegaConf.create(off))
    with pytest.raises(CheckpointError, match=r"s\.pt: saved with model\.features\.harmonic_centre=\(absent\), "
                                              r"the current config has model\.features\.harmonic_centre=True;"):
        check_config(tmp_path / "s.pt", saved, OmegaConf.create(on))
    # an option added with another value for what the code did before it (the paper's MSE)
    before_loss = {"trainer.supervised": {"lr": 0.001}}
    assert first_difference(before_loss, {"trainer.supervised": {"lr": 0.001, "loss": "mse"}}, "") is None
    assert first_difference(before_loss, {"trainer.supervised": {"lr": 0.001, "loss": "chord"}}, "") == (
        "trainer.supervised.loss", ABSENT, "chord")


def test_a_state_saved_with_a_removed_option_resumes_where_it_was_off(tmp_path):
    """A state saved before an option was removed resumes where the option had the value that
    did what the code does without it, and is refused with any other."""
    from omegaconf import OmegaConf

    from phase_rl.trainers.checkpointing import ABSENT, check_config, first_difference

    now = {"trainer.supervised": {"lr": 0.001}}
    off = {"trainer.supervised": {"lr": 0.001, "burn_in": 0, "burn_in_share": 1.0, "stream_start_share": 0.0,
                                  "stream_start_copies": 0, "stream_start_buffer_samples": None}}
    current = OmegaConf.create({"trainer": {"supervised": {"lr": 0.001}}})  # (a state keeps sections by dotted name)
    assert first_difference(off, now, "") is None
    check_config(tmp_path / "s.pt", off, current)
    features = {"model": {"features": {"scale": "adaptive", "whole_cycle_centre": False}}}
    assert first_difference(features, {"model": {"features": {"scale": "adaptive"}}}, "") is None
    data = {"data": {"synthetic": {"groups": 48, "stepping_groups": [], "tempo_step": 0.1, "tempo_step_s": 0.1,
                                   "tempo_step_memory_s": 2.0}}}
    assert first_difference(data, {"data": {"synthetic": {"groups": 48}}}, "") is None
    stepping = {"data": {"synthetic": {"groups": 48, "stepping_groups": [37, 38]}}}
    assert first_difference(stepping, {"data": {"synthetic": {"groups": 48}}}, "") == (
        "data.synthetic.stepping_groups", [37, 38], ABSENT)
    on = {"trainer.supervised": {"lr": 0.001, "burn_in": 300}}
    assert first_difference(on, now, "") == ("trainer.supervised.burn_in", 300, ABSENT)
    with pytest.raises(CheckpointError, match=r"s\.pt: saved with trainer\.supervised\.burn_in=300, "
                                              r"the current config has trainer\.supervised\.burn_in=\(absent\);"):
        check_config(tmp_path / "s.pt", on, current)
