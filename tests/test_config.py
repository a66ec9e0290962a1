"""The config schema: stages and every former string option are Enum fields refused at compose time."""

import pytest
from helpers import composed
from hydra.errors import ConfigCompositionException
from omegaconf.errors import ValidationError

from phase_rl.config import Stage
from phase_rl.train import STAGES

ENUM_OPTIONS = [
    ("stages=[estimator,typo]", "stages"),
    ("transforms.backend=compiled", "transforms.backend"),
    ("transforms.motion.noise_unit=inch", "transforms.motion.noise_unit"),
    ("env.integrator=rk45", "env.integrator"),
    ("trainer.dqn.loss_function=huber", "trainer.dqn.loss_function"),
    ("trainer.dqn.target_update=polyak", "trainer.dqn.target_update"),
    ("trainer.dqn.logger=wandb", "trainer.dqn.logger"),
    ("trainer.dqn_eval.baselines=[fixed,pid]", "trainer.dqn_eval.baselines"),
    ("trainer.evaluation.baselines=[echt,hilbert]", "trainer.evaluation.baselines"),
    ("trainer.supervised.loss=l1", "trainer.supervised.loss"),
    ("trainer.supervised.lr_schedule=step", "trainer.supervised.lr_schedule"),
    ("trainer.supervised.calibration=buffer", "trainer.supervised.calibration"),
    ("model.features.scale=bogus", "model.features.scale"),
]


def test_every_stage_has_a_runner():
    assert set(STAGES) == set(Stage)


@pytest.mark.parametrize("override, key", ENUM_OPTIONS)
def test_a_bad_enum_value_fails_at_compose_time(override, key):
    with pytest.raises((ConfigCompositionException, ValidationError)) as error:
        composed(override)
    message = str(error.value) + str(error.value.__cause__ or "")
    assert key.rsplit(".", 1)[-1] in message and "Invalid value" in message


def test_enum_values_compare_as_their_strings():
    cfg = composed("transforms.backend=compile", "env.integrator=euler")
    assert cfg.transforms.backend == "compile" and cfg.env.integrator == "euler"
    assert str(cfg.transforms.backend) == "compile"


@pytest.mark.slow
def test_hydras_compose_api_needs_no_import_of_the_schemas(tmp_path):
    """Hydra loads the hydra_plugins.phase_rl_schemas plugin, which registers the schemas."""
    import subprocess
    import sys

    code = ("from hydra import compose, initialize_config_module\n"
            "with initialize_config_module('phase_rl.conf', version_base='1.3'):\n"
            "    cfg = compose('config', overrides=['+experiment=closed_loop', 'transforms.backend=compile'])\n"
            "print(cfg.transforms.name, cfg.transforms.backend, list(map(str, cfg.stages)))\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, check=True).stdout
    assert out.split() == ["estimated_phase", "compile", "['closed_loop']"]


CHAIN_WITHOUT_HOLD = ("transforms.chain=[{_target_: phase_rl.factories.motion_synthesis}, "
                      "{_target_: phase_rl.transforms.CalibrationBuffer, samples: 3}, "
                      "{_target_: phase_rl.factories.phase_estimator}, "
                      "{_target_: phase_rl.factories.sync_observation, phase_key: phase_est}]")


@pytest.mark.parametrize("override, kinds", [
    (CHAIN_WITHOUT_HOLD, ["MotionSynthesis", "CalibrationBuffer", "PhaseEstimator", "SyncObservation"]),
    (CHAIN_WITHOUT_HOLD[:-1] + ", {_target_: phase_rl.factories.hold_until_observed}, "
                              "{_target_: torchrl.envs.StepCounter}]",
     ["MotionSynthesis", "CalibrationBuffer", "PhaseEstimator", "SyncObservation", "HoldUntilObserved", "StepCounter"]),
])
def test_a_transform_dropped_or_added_on_the_command_line_runs(override, kinds):
    """The closed loop's chain edited from the command line, no code: built, spec-checked, rolled out."""
    from torchrl.envs import check_env_specs

    from phase_rl.factories import make_env

    cfg = composed("+experiment=closed_loop", "data=tiny", override)
    env = make_env(cfg, batch_size=[2])
    assert [type(t).__name__ for t in env.transform] == kinds
    check_env_specs(env)
    rollout = env.rollout(20, lambda td: td.set("action", env.action_spec.zero()))
    assert rollout["next", "observation"].shape == (2, 20, 3)


def test_a_chain_entry_without_a_target_is_one_line():
    from phase_rl.errors import PhaseRLError
    from phase_rl.factories import build_chain

    cfg = composed("+experiment=closed_loop", "data=tiny", "transforms.chain=[{phase_key: phase}]")
    with pytest.raises(PhaseRLError, match=r"transforms.chain\[0\]: needs a _target_"):
        build_chain(cfg)
