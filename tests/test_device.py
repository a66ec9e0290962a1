"""``device`` (root config key) reaches env, estimation transforms, networks and replay buffer alike."""

from __future__ import annotations

import pytest
import torch
from helpers import composed

from phase_rl.errors import PhaseRLError
from phase_rl.factories import make_env
from phase_rl.modules.qnet import read_checkpoint
from phase_rl.run import Run
from phase_rl.trainers.dqn import train_dqn
from phase_rl.transforms.estimation import (
    CalibrationBuffer,
    MotionSynthesis,
    PhaseEstimator,
)

torch.set_num_threads(1)

DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA"))]

TINY_ESTIMATED = [
    "transforms=estimated_phase",
    "trainer.dqn.total_frames=800",
    "trainer.dqn.frames_per_batch=400",
    "trainer.dqn.num_envs=4",
    "trainer.dqn.init_random_frames=400",
    "trainer.dqn.annealing_frames=800",
    "trainer.dqn.batch_size=16",
    "trainer.dqn.eval_every_frames=0",
    "trainer.dqn.logger=null",
    "progress=false",
]


def leaves_on(td, device: torch.device) -> list:
    """The keys of ``td`` whose tensors are not on ``device``."""
    return [key for key, value in td.items(include_nested=True, leaves_only=True) if value.device.type != device.type]


@pytest.mark.parametrize("device", DEVICES)
def test_env_and_full_estimation_chain_run_on_the_device(device):
    dev = torch.device(device)
    cfg = composed("transforms=estimated_phase", f"device={device}", "env.episode_length_s=0.2")
    env = make_env(cfg, batch_size=[2], device=device, seed=0)
    assert env.device.type == dev.type and env.base_env.rng.device.type == dev.type
    traj = env.rollout(30, break_when_any_done=False)  # resets every env at sample 20
    assert traj.device.type == dev.type and not leaves_on(traj, dev)
    assert traj["next", "phase_est_valid"][:, 15:20].all()  # estimates come (calibration 3 + window)
    motion, calibration, estimator = (t for t in env.transform if isinstance(t, (MotionSynthesis, CalibrationBuffer,
                                                                                 PhaseEstimator)))
    assert motion.generator.device.type == dev.type
    assert {calibration.buffer.device.type, calibration.count.device.type} == {dev.type}
    assert next(estimator.estimator.parameters()).device.type == dev.type
    assert estimator.state.run.device.type == dev.type and estimator.state.hidden.device.type == dev.type
    # a partial reset keeps the other env's state, on the device
    td = traj[:, -1]["next"].exclude("done", "terminated", "truncated")
    td["_reset"] = torch.tensor([[True], [False]], device=dev)
    out = env.reset(td)
    assert out["sample"][:, 0].tolist() == [0, traj["next", "sample"][1, -1, 0].item()]
    assert not leaves_on(out, dev)


@pytest.mark.parametrize("device", DEVICES)
def test_tiny_dqn_training_on_the_device(tmp_path, device):
    cfg = composed(*TINY_ESTIMATED, f"device={device}")
    run = Run(dir=tmp_path)
    path = train_dqn(cfg, run)
    stats = run.results["dqn"]["group1"]
    assert stats["frames"] == 800 and stats["updates"] > 0
    payload = read_checkpoint(path)  # weights are saved on the CPU whatever the device
    assert all(v.device.type == "cpu" for v in payload["state_dict"].values())


@pytest.mark.parametrize("bad", ["gpu", "cuda:x", "tpu", "banana:0"])
def test_invalid_device_is_a_one_line_error_naming_device(tmp_path, bad):
    cfg = composed(f"device={bad}")
    with pytest.raises(PhaseRLError, match=r"^device: ") as error:
        make_env(cfg, batch_size=[1], device=cfg.device)
    assert "\n" not in str(error.value)
    with pytest.raises(PhaseRLError, match=r"^device: "):
        train_dqn(cfg, Run(dir=tmp_path))


@pytest.mark.skipif(torch.cuda.is_available(), reason="CUDA is available here")
def test_cuda_without_cuda_is_a_one_line_error():
    cfg = composed("device=cuda")
    with pytest.raises(PhaseRLError, match=r"^device: 'cuda'.*CUDA is not available"):
        make_env(cfg, batch_size=[1], device=cfg.device)
