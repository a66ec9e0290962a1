"""DQN: decision transitions, an end-to-end tiny run, checkpoints, baselines, experiments."""

from __future__ import annotations

import json
import math

import pytest
import torch
from helpers import composed
from omegaconf import OmegaConf
from tensordict import TensorDict

from phase_rl.envs.kuramoto import build_adjacency
from phase_rl.errors import CheckpointError, PhaseRLError
from phase_rl.evaluation.controllers import (
    ConstantAction,
    PhaseLockingController,
    baseline_env_config,
    baseline_policy,
)
from phase_rl.evaluation.dqn_eval import group_env_config, rollout, time_averaged_r
from phase_rl.factories import make_env
from phase_rl.modules.qnet import (
    load_agent,
    make_qvalue_actor,
    read_checkpoint,
    save_agent,
    shipped_checkpoint,
)
from phase_rl.run import Run
from phase_rl.signal.circular import order_parameter
from phase_rl.train import run_stages
from phase_rl.trainers.dqn import (
    decision_transitions,
    make_collector,
    train_dqn,
    worker_seeds,
)

torch.set_num_threads(1)

TINY = [
    "trainer.dqn.total_frames=6400",
    "trainer.dqn.frames_per_batch=1600",
    "trainer.dqn.num_envs=16",
    "trainer.dqn.init_random_frames=1600",
    "trainer.dqn.annealing_frames=3200",
    "trainer.dqn.log_every=1",
    "trainer.dqn.eval_trials=2",
    "trainer.dqn.eval_duration_s=1.0",
    "trainer.dqn_eval.trials=2",
    "trainer.dqn_eval.duration_s=1.0",
    "progress=false",
]


# ---------------------------------------------------------------------- decision transitions
def test_decision_transitions_aggregate_each_control_period():
    n, t, k = 2, 6, 3
    idx = torch.arange(n * t, dtype=torch.float32).reshape(n, t)
    batch = TensorDict(
        {
            "observation": idx.unsqueeze(-1).expand(n, t, 3).clone(),
            "action": torch.arange(n * t).reshape(n, t),
            "decision": (torch.arange(t) % k == 0).expand(n, t).unsqueeze(-1).clone(),
            "next": {
                "observation": (idx + 100).unsqueeze(-1).expand(n, t, 3).clone(),
                "reward": idx.unsqueeze(-1).clone(),
                "done": torch.zeros(n, t, 1, dtype=torch.bool),
                "terminated": torch.zeros(n, t, 1, dtype=torch.bool),
                "truncated": torch.zeros(n, t, 1, dtype=torch.bool),
            },
        },
        batch_size=[n, t],
    )
    batch["next", "done"][1, 5] = True
    out = decision_transitions(batch, k)
    assert out.shape == (n, t // k)
    assert out["action"].tolist() == [[0, 3], [6, 9]]
    assert out["observation"][..., 0].tolist() == [[0, 3], [6, 9]]
    assert out["next", "observation"][..., 0].tolist() == [[102, 105], [108, 111]]
    assert out["next", "reward"][..., 0].tolist() == [[1, 4], [7, 10]]  # mean of the 3 samples
    assert out["next", "done"][..., 0].tolist() == [[False, False], [False, True]]
    batch["next", "done"][0, 1] = True
    with pytest.raises(PhaseRLError, match="inside a control period"):
        decision_transitions(batch, k)
    with pytest.raises(PhaseRLError, match="multiple"):
        decision_transitions(batch, 4)


def test_collected_batch_transitions_from_the_env():
    cfg = composed()
    env = make_env(cfg, batch_size=[2])
    traj = env.rollout(40, break_when_any_done=False)
    out = decision_transitions(traj, 10)
    assert out.shape == (2, 4)
    assert torch.equal(out["observation"], traj["observation"][:, ::10])
    assert torch.equal(out["next", "observation"], traj["next", "observation"][:, 9::10])
    assert torch.equal(out["observation"][:, 1:], out["next", "observation"][:, :-1])
    assert torch.allclose(out["next", "reward"][..., 0], traj["next", "r"][..., 0].reshape(2, 4, 10).mean(-1))


# ---------------------------------------------------------------------- end to end
def test_tiny_training_run_writes_checkpoint_log_and_results(tmp_path):
    copy = tmp_path / "copy" / "agent.pt"
    cfg = composed("+experiment=dqn_group1", *TINY, f"trainer.dqn.checkpoint={copy}")
    assert list(cfg.stages) == ["dqn", "dqn_eval"]
    run = run_stages(cfg, tmp_path)
    ckpt = tmp_path / "dqn" / "agent_group1.pt"
    assert ckpt.is_file() and copy.is_file()
    payload = read_checkpoint(ckpt)
    assert payload["env_name"] == "group1" and len(payload["actions"]) == 11 and payload["hidden_sizes"] == [128, 64]
    assert payload["frames"] == 6400
    logs = list((tmp_path / "logs").rglob("*.csv"))
    assert {p.stem for p in logs} >= {"r_mean", "loss", "epsilon"}
    assert len((tmp_path / "logs" / "dqn" / "scalars" / "train" / "r_mean.csv").read_text().splitlines()) == 4
    results = json.loads((tmp_path / "results.json").read_text())
    g1 = results["groups"]["group1"]
    assert set(g1["baselines"]) == {"no_agent", "fixed", "kuramoto", "phase_locking"}
    for entry in [g1["dqn"], *g1["baselines"].values()]:
        assert 0.0 < entry["r_mean"] <= 1.0 and entry["r_std"] >= 0.0 and len(entry["r_trials"]) == 2
    assert g1["checkpoint"] == str(ckpt)  # the run's own agent, not the shipped one
    assert results["dqn"]["group1"]["frames"] == 6400
    assert 0.0 < results["dqn"]["group1"]["validation_r_mean"] <= 1.0  # validated once, at the end
    assert (tmp_path / "dqn_eval.png").is_file()
    assert run.results == results


def test_frames_per_batch_must_hold_whole_decisions(tmp_path):
    cfg = composed(*TINY, "trainer.dqn.frames_per_batch=1650")
    with pytest.raises(PhaseRLError, match="trainer.dqn.frames_per_batch"):
        train_dqn(cfg, Run(dir=tmp_path))


# ---------------------------------------------------------------------- multi-process collection
def test_worker_seeds_are_distinct_and_deterministic():
    assert worker_seeds(7, 1) == [7]  # one process: the single-process run is unchanged
    seeds = worker_seeds(7, 4)
    assert seeds == worker_seeds(7, 4) and len(set(seeds)) == 4 and 7 not in seeds
    assert not set(seeds) & set(worker_seeds(8, 4))


def test_worker_env_constructor_is_picklable_and_seeded():
    import functools
    import pickle

    from phase_rl.factories import make_worker_env

    cfg = composed()
    plain = OmegaConf.to_container(cfg, resolve=True)
    fns = [pickle.loads(pickle.dumps(functools.partial(make_worker_env, plain, 2, "cpu", s)))
           for s in worker_seeds(cfg.seed, 2)]
    first = [fn().reset()["phase"] for fn in fns]
    assert first[0].shape == (2, 8) and not torch.equal(first[0], first[1])
    assert torch.equal(fns[0]().reset()["phase"], first[0])  # deterministic


@pytest.mark.slow
def test_multi_process_collection_gives_whole_batches_and_syncs_the_policy():
    cfg = composed(*TINY, "trainer.dqn.num_envs=4", "trainer.dqn.frames_per_batch=400", "trainer.dqn.total_frames=800",
                   "trainer.dqn.init_random_frames=0", "trainer.dqn.num_collectors=2", "trainer.dqn.collector_threads=1")
    from tensordict.nn import TensorDictSequential
    from torchrl.data import Categorical
    from torchrl.modules import EGreedyModule

    env = make_env(cfg, batch_size=[4])
    actor = make_qvalue_actor(11, [8], spec=Categorical(11))
    greedy = EGreedyModule(Categorical(11), eps_init=0.0, eps_end=0.0)
    collector = make_collector(cfg, env, TensorDictSequential(actor, greedy), torch.device("cpu"))
    try:
        for data in collector:
            assert data.shape == (4, 100)  # workers concatenated on the env dimension
            assert not torch.equal(data["phase"][:2, 0], data["phase"][2:, 0])  # seeded differently
            with torch.no_grad():  # the workers act with the main process's current weights
                expected = actor(data.select("observation").clone())["action_value"]
                torch.testing.assert_close(data["action_value"], expected)
                for p in actor.parameters():
                    p.add_(1.0)
            collector.update_policy_weights_()
    finally:
        collector.shutdown()


@pytest.mark.slow
def test_multi_process_training_has_the_frames_and_updates_of_one_process(tmp_path):
    budget = ["trainer.dqn.eval_every_frames=0", "trainer.dqn.logger=null", "trainer.dqn.num_envs=4",
              "trainer.dqn.frames_per_batch=400", "trainer.dqn.total_frames=1200", "trainer.dqn.init_random_frames=400"]
    stats = {}
    for n in (1, 2):
        run = Run(dir=tmp_path / str(n))
        train_dqn(composed(*TINY, *budget, f"trainer.dqn.num_collectors={n}", "trainer.dqn.collector_threads=1"), run)
        stats[n] = run.results["dqn"]["group1"]
    for key in ("frames", "decisions", "updates"):
        assert stats[1][key] == stats[2][key], key
    assert stats[2]["num_collectors"] == 2 and 0.0 < stats[2]["final_train_r_mean"] <= 1.0


def test_num_collectors_must_divide_num_envs(tmp_path):
    for n in (0, 3):
        with pytest.raises(PhaseRLError, match="trainer.dqn.num_collectors"):
            train_dqn(composed(*TINY, f"trainer.dqn.num_collectors={n}"), Run(dir=tmp_path))


# ---------------------------------------------------------------------- checkpoints
def test_checkpoint_roundtrip_and_errors(tmp_path):
    actor = make_qvalue_actor(11)
    actions = [round(-0.5 + 0.1 * i, 1) for i in range(11)]
    path = save_agent(tmp_path / "a.pt", actor, actions=actions, hidden_sizes=[128, 64], env_name="group1")
    loaded = load_agent(path, actions=actions)
    obs = TensorDict({"observation": torch.randn(5, 3)}, batch_size=[5])
    assert torch.equal(actor(obs.clone())["action_value"], loaded(obs.clone())["action_value"])

    with pytest.raises(CheckpointError, match="missing.pt"):
        load_agent(tmp_path / "missing.pt")
    with pytest.raises(CheckpointError, match=r"a\.pt.*11 actions.*has 5"):
        load_agent(path, actions=[-0.2, -0.1, 0.0, 0.1, 0.2])
    (tmp_path / "junk.pt").write_text("not a checkpoint")
    with pytest.raises(CheckpointError, match="junk.pt"):
        load_agent(tmp_path / "junk.pt")


def test_eval_with_checkpoint_of_other_action_count_fails_at_start(tmp_path):
    ckpt = save_agent(tmp_path / "five.pt", make_qvalue_actor(5), actions=[-0.2, -0.1, 0.0, 0.1, 0.2],
                      hidden_sizes=[128, 64], env_name="group1")
    cfg = composed("+experiment=dqn_eval", *TINY, f"+trainer.dqn_eval.checkpoints.group1={ckpt}")
    with pytest.raises(CheckpointError, match="five.pt"):
        run_stages(cfg, tmp_path / "run")
    cfg = composed("+experiment=dqn_eval", *TINY, f"+trainer.dqn_eval.checkpoints.group1={tmp_path / 'nope.pt'}")
    with pytest.raises(CheckpointError, match="nope.pt"):
        run_stages(cfg, tmp_path / "run2")


@pytest.mark.parametrize("group", ["group1", "group2"])
def test_shipped_agent_loads_and_beats_a_random_policy(group):
    path = shipped_checkpoint(group)
    payload = read_checkpoint(path)
    assert payload["env_name"] == group and payload["env_config"]["name"] == group
    cfg = composed(f"env={group}", "env.episode_length_s=10")
    actor = load_agent(path, actions=cfg.env.actions)
    env = make_env(cfg, batch_size=[4])
    agent = time_averaged_r(rollout(env, actor, 10.0, seed=5)).mean()
    random = time_averaged_r(rollout(env, lambda td: td.set("action", env.action_spec.rand()), 10.0, seed=5)).mean()
    assert agent > random + 0.02, (agent, random)


# ---------------------------------------------------------------------- baselines and eval helpers
def test_group_env_config_takes_the_group_file_on_the_shared_settings():
    cfg = composed("env.sigma_omega=0.25")
    g2 = group_env_config(cfg, "group2")
    assert g2.name == "group2" and g2.coupling == pytest.approx(4.40 / 7) and g2.sigma_omega == 0.25
    assert group_env_config(cfg, "group1") is cfg.env
    with pytest.raises(PhaseRLError, match="group9"):
        group_env_config(cfg, "group9")


def test_baselines_on_the_same_seed():
    cfg = composed("env.episode_length_s=3")
    env_cfg = cfg.env
    trajectories = {}
    for name in ("no_agent", "fixed", "kuramoto", "phase_locking"):
        variant = baseline_env_config(env_cfg, name)
        run_cfg = OmegaConf.merge(cfg, {"env": variant})
        env = make_env(run_cfg, batch_size=[3])
        trajectories[name] = rollout(env, baseline_policy(name, variant), 3.0, seed=11)
    mean = sum(env_cfg.natural_frequencies) / 7
    # same seed → same initial phases for every baseline
    for name in trajectories:
        assert torch.equal(trajectories[name]["phase"][:, 0], trajectories["fixed"]["phase"][:, 0])
    # fixed and kuramoto keep the agent at the group's mean natural frequency
    for name in ("fixed", "kuramoto"):
        assert torch.allclose(trajectories[name]["next", "omega"][..., -1], torch.tensor(mean), atol=1e-6)
    # fixed: the agent runs freely; kuramoto: it is pulled by the others
    fixed = trajectories["fixed"]
    step = (fixed["next", "phase"][..., -1] - fixed["phase"][..., -1]).remainder(2 * math.pi)
    assert torch.allclose(step, torch.tensor(0.01 * mean), atol=1e-5)
    assert baseline_env_config(env_cfg, "kuramoto").agent_coupled
    # no_agent: the others do not feel the agent, r is theirs only
    a = torch.tensor(baseline_env_config(env_cfg, "no_agent").adjacency)
    assert (a[-1] == 0).all() and (a[:, -1] == 0).all()
    assert torch.equal(a[:7, :7], build_adjacency(env_cfg.adjacency, 8)[:7, :7].to(a.dtype))  # the others' graph kept
    r7 = time_averaged_r(trajectories["no_agent"], others_only=True)
    assert torch.allclose(r7, order_parameter(trajectories["no_agent"]["next", "phase"][..., :7]).mean(-1))
    # phase locking moves the agent's frequency
    assert trajectories["phase_locking"]["next", "omega"][..., -1].std() > 0.01
    with pytest.raises(PhaseRLError, match="baseline"):
        baseline_env_config(env_cfg, "oracle")


def test_phase_locking_controller_sign():
    ctrl = PhaseLockingController([-0.5, 0.0, 0.5], controlled=-1, dt=0.01, gain=2.0)
    # the agent leads the others by 0.5 rad at equal frequency → slow down
    td = TensorDict(
        {"phase": torch.tensor([[0.0, 0.0, 0.5]]), "omega": torch.tensor([[4.0, 4.0, 4.0]]),
         "sample": torch.zeros(1, 1, dtype=torch.int64)},
        batch_size=[1],
    )
    assert ctrl(td)["action"].item() == 0
    td["phase"] = torch.tensor([[0.0, 0.0, -0.5]])
    ctrl.reset()
    assert ctrl(td)["action"].item() == 2
    assert ConstantAction(4)(td)["action"].item() == 4


def test_experiment_configs_compose():
    for name, group in (("dqn_group1", "group1"), ("dqn_group2", "group2")):
        cfg = composed(f"+experiment={name}")
        assert cfg.name == name and list(cfg.stages) == ["dqn", "dqn_eval"] and cfg.env.name == group
        assert cfg.trainer.dqn.checkpoint is None  # training never overwrites the shipped agent by default
    cfg = composed("+experiment=dqn_eval")
    assert list(cfg.stages) == ["dqn_eval"] and list(cfg.trainer.dqn_eval.groups) == ["group1", "group2"]


def test_closed_loop_chains_keep_the_runs_transforms_overrides():
    """+experiment=closed_loop transforms.calibration_samples=20 runs its estimated chain with
    l = 20: the chain files set only the chain, the run's other transforms keys stay."""
    from types import SimpleNamespace

    from phase_rl.evaluation.closed_loop import with_transforms

    cfg = composed("+experiment=closed_loop", "transforms.calibration_samples=20", "transforms.backend=compile")
    run = SimpleNamespace(artifacts={})
    estimated = with_transforms(cfg, run, cfg.env, "estimated_phase").transforms
    assert estimated.name == "estimated_phase" and estimated.chain[1].samples == 20
    assert [entry._target_.rsplit(".", 1)[1] for entry in estimated.chain] == [
        "motion_synthesis", "CalibrationBuffer", "phase_estimator", "sync_observation", "hold_until_observed"]
    assert (estimated.calibration_samples, estimated.backend) == (20, "compile")
    true = with_transforms(cfg, run, cfg.env, "true_phase").transforms
    assert true.name == "true_phase" and [entry.phase_key for entry in true.chain] == ["phase"]


@pytest.mark.parametrize("chain, arms", [
    (None, ("true_phase", "estimated_phase")),
    ("estimated_phase_known_agent", ("true_phase", "estimated_phase_known_agent")),
])
def test_the_closed_loop_estimates_with_the_runs_own_chain(chain, arms):
    from phase_rl.evaluation.closed_loop import loop_arms

    cfg = composed("+experiment=closed_loop", *([f"transforms={chain}"] if chain else []))
    assert tuple(loop_arms(cfg).values()) == arms and tuple(loop_arms(cfg)) == ("true_phase", "estimated_phase")


def test_estimated_chains_hold_the_agent_until_observed():
    from types import SimpleNamespace

    from phase_rl.evaluation.closed_loop import with_transforms
    from phase_rl.factories import build_chain
    from phase_rl.transforms.hold import HoldUntilObserved

    cfg = composed("+experiment=closed_loop")
    run = SimpleNamespace(artifacts={})
    for chain, expected in (("estimated_phase", True), ("true_phase", False)):
        transforms = build_chain(with_transforms(cfg, run, cfg.env, chain))
        holds = [t for t in transforms if isinstance(t, HoldUntilObserved)]
        assert len(holds) == int(expected)
        if holds:  # the action of the smallest frequency change, 0.0 rad/s
            assert cfg.env.actions[holds[0].hold] == 0.0 and holds[0].valid_key == "phase_est_valid"


@pytest.mark.parametrize("chain, key", [("estimated_phase", None), ("estimated_phase_known_agent", "phase")])
def test_estimated_chains_read_the_agents_own_phase_as_configured(chain, key):
    from phase_rl.factories import build_chain
    from phase_rl.transforms.sync_observation import SyncObservation

    cfg = composed("+experiment=closed_loop", f"transforms={chain}")
    sync = [t for t in build_chain(cfg) if isinstance(t, SyncObservation)]
    assert len(sync) == 1 and sync[0].agent_phase_key == key and sync[0].phase_key == "phase_est"


def test_holding_needs_a_zero_action():
    from types import SimpleNamespace

    from phase_rl.evaluation.closed_loop import with_transforms
    from phase_rl.factories import build_chain

    cfg = composed("+experiment=closed_loop", "env.actions=[-0.5,0.5]")
    with pytest.raises(PhaseRLError, match=r"env\.actions: holding the frequency needs a Δω = 0 action"):
        build_chain(with_transforms(cfg, SimpleNamespace(artifacts={}), cfg.env, "estimated_phase"))


def test_paired_difference_sees_a_small_cost_that_the_trial_spread_hides():
    """Trials spread by 0.1 while the estimated run costs each 0.01 ± 0.002: the independent
    t-test cannot tell, the paired interval holds the cost and excludes 0."""
    import scipy.stats

    from phase_rl.evaluation.closed_loop import closed_loop_table, paired_difference

    generator = torch.Generator().manual_seed(0)
    r_true = 0.6 + 0.1 * torch.randn(20, generator=generator, dtype=torch.float64)
    r_est = r_true - 0.01 + 0.002 * torch.randn(20, generator=generator, dtype=torch.float64)
    paired = paired_difference(r_true, r_est)
    assert paired["low"] < -0.01 < paired["high"] < 0.0 and paired["p_value"] < 1e-6
    assert paired["mean"] == pytest.approx(float((r_est - r_true).mean()))
    assert scipy.stats.ttest_ind(r_true.numpy(), r_est.numpy()).pvalue > 0.5
    for undefined in (paired_difference(r_true[:1], r_est[:1]), paired_difference(r_true, r_true - 0.01)):
        assert math.isnan(undefined["low"]) and math.isnan(undefined["high"]) and math.isnan(undefined["p_value"])
    entry = {"r_true_mean": 0.6, "r_true_std": 0.1, "r_est_mean": 0.59, "r_est_std": 0.1, "p_value": 0.8,
             "r_difference": paired["mean"], "r_difference_ci95": [paired["low"], paired["high"]],
             "phase_error_mean": 0.05, "phase_error_std": 0.01}
    assert f"| {paired['mean']:+.4f} ({paired['low']:+.4f} to {paired['high']:+.4f}) |" in closed_loop_table({"group1": entry})


def test_dqn_trains_on_noisy_phases_and_validates_on_exact_ones(tmp_path, monkeypatch):
    """trainer.dqn.phase_noise: PhaseNoise in the training env's chain only."""
    import phase_rl.trainers.dqn as dqn
    from phase_rl.transforms.phase_noise import PhaseNoise

    built = []

    def recording_make_env(cfg, *args, **kwargs):
        env = make_env(cfg, *args, **kwargs)
        built.append([t for t in env.transform if isinstance(t, PhaseNoise)])
        return env

    monkeypatch.setattr(dqn, "make_env", recording_make_env)
    train_dqn(composed(*TINY, "trainer.dqn.phase_noise=0.2"), Run(dir=tmp_path))
    training, validation = built
    assert [t.sigma for t in training] == [0.2] and validation == []
