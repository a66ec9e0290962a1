"""KuramotoEnv and SyncObservation: specs, dynamics against scipy, resets, seeding, errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.utils import instantiate
from scipy.integrate import solve_ivp
from tensordict import TensorDict
from torchrl.envs import check_env_specs

import phase_rl.config  # noqa: F401
from phase_rl.config import CONF_DIR
from phase_rl.envs import KuramotoEnv
from phase_rl.errors import PhaseRLError
from phase_rl.factories import build_chain, make_env
from phase_rl.signal.circular import order_parameter, wrap
from phase_rl.transforms import SyncObservation
from phase_rl.transforms.sync_observation import sync_observation

torch.set_num_threads(1)

GROUP1 = [4.2568, 4.3143, 4.6691, 4.2951, 4.3623, 2.9433, 4.2184]


def env_kwargs(**overrides):
    kwargs = dict(natural_frequencies=GROUP1, coupling=1.25 / 7, sigma_omega=0.1, batch_size=[3], seed=0)
    kwargs.update(overrides)
    return kwargs


@pytest.fixture
def cfg():
    GlobalHydra.instance().clear()
    with initialize_config_dir(CONF_DIR, version_base="1.3"):
        yield compose("config")
    GlobalHydra.instance().clear()


def zero_action(env, b):
    return torch.full((b,), env.action_index(0.0), dtype=torch.int64)


# ---------------------------------------------------------------------- specs
@pytest.mark.parametrize("b", [1, 4])
def test_check_env_specs_bare(b):
    env = KuramotoEnv(**env_kwargs(batch_size=[b]))
    check_env_specs(env)
    td = env.reset()
    assert td["phase"].shape == (b, 8) and td["omega"].shape == (b, 8)
    assert td["r"].shape == (b, 1) and td["decision"].shape == (b, 1) and td["decision"].all()


@pytest.mark.parametrize("b", [1, 4])
def test_check_env_specs_with_sync_observation(cfg, b):
    env = make_env(cfg, batch_size=[b])
    check_env_specs(env)
    assert env.observation_spec["observation"].shape == (b, 3)


def test_hydra_instantiate_builds_env(cfg):
    env = instantiate(cfg.env, batch_size=[5])
    assert isinstance(env, KuramotoEnv)
    assert env.batch_size == (5,) and env.m == 8 and env.controlled == 7 and env.name == "group1"
    assert [type(t).__name__ for t in build_chain(cfg)] == ["SyncObservation"]


# ---------------------------------------------------------------------- dynamics vs scipy
def reference(env, phase0, omega, seconds):
    a = env.adjacency.numpy()
    c = env.coupling
    om = omega.numpy().astype(np.float64)

    def rhs(_t, th):
        return om + c * (a * np.sin(th[None, :] - th[:, None])).sum(1)

    times = np.arange(1, round(seconds / env.dt) + 1) * env.dt
    sol = solve_ivp(rhs, (0, times[-1]), phase0.numpy().astype(np.float64), t_eval=times, rtol=1e-11, atol=1e-11,
                    method="DOP853")
    return torch.from_numpy(sol.y.T)


@pytest.mark.parametrize(
    ("integrator", "dtype", "tol"),
    [("rk4", torch.float64, 1e-7), ("rk4", torch.float32, 2e-4), ("euler", torch.float64, 5e-2)],
)
@pytest.mark.parametrize("adjacency", ["complete", "ring"])
def test_trajectory_matches_solve_ivp(integrator, dtype, tol, adjacency):
    """σ_ω = 0 (ω constant), 5 s at dt = 0.01: RK4 to 1e-7 rad (float64) / 2e-4 (float32), Euler to 5e-2."""
    env = KuramotoEnv(**env_kwargs(batch_size=[1], sigma_omega=0.0, integrator=integrator, adjacency=adjacency,
                                   coupling=0.6), dtype=dtype)
    td = env.reset()
    phase0, omega = td["phase"][0].clone(), td["omega"][0].clone()
    steps = []
    for _ in range(500):
        td["action"] = zero_action(env, 1)
        td = env.step(td)["next"]
        steps.append(td["phase"][0].double())
    ref = reference(env, phase0, omega, 5.0)
    err = wrap(torch.stack(steps) - ref).abs().max().item()
    assert err < tol, err
    if integrator == "euler":
        assert err > 1e-5  # first order: visibly worse than RK4, so the test would see a swap


def test_agent_coupled_follows_the_field():
    explicit = (torch.rand(8, 8, generator=torch.Generator().manual_seed(1)) < 0.5).double().tolist()
    for coupled in (False, True):
        env = KuramotoEnv(**env_kwargs(batch_size=[1], sigma_omega=0.0, adjacency=explicit, agent_coupled=coupled,
                                       coupling=0.5), dtype=torch.float64)
        expected = torch.tensor(explicit, dtype=torch.float64)
        if not coupled:
            expected[-1] = 0.0
        assert torch.equal(env.adjacency, expected)
        td = env.reset()
        phase0, omega = td["phase"][0].clone(), td["omega"][0].clone()
        for _ in range(200):
            td["action"] = zero_action(env, 1)
            td = env.step(td)["next"]
        ref = reference(env, phase0, omega, 2.0)[-1]
        assert wrap(td["phase"][0] - ref).abs().max() < 1e-8
    # not coupled: the agent runs at exactly ω_a
    env = KuramotoEnv(**env_kwargs(batch_size=[2], sigma_omega=0.0, coupling=2.0), dtype=torch.float64)
    td = env.reset()
    start = td["phase"][:, -1].clone()
    for _ in range(37):
        td["action"] = zero_action(env, 2)
        td = env.step(td)["next"]
    assert torch.allclose(wrap(td["phase"][:, -1] - start - 0.37 * env.agent_initial_frequency), torch.zeros(2).double(),
                          atol=1e-9)


def test_noise_is_fresh_every_sample_with_the_configured_std():
    env = KuramotoEnv(**env_kwargs(batch_size=[256], sigma_omega=0.3))
    td = env.reset()
    draws = []
    for _ in range(20):
        td["action"] = zero_action(env, 256)
        td = env.step(td)["next"]
        draws.append(td["omega"][:, :7])
    draws = torch.stack(draws)
    assert not torch.equal(draws[0], draws[1])
    assert torch.allclose(draws.mean((0, 1)), torch.tensor(GROUP1), atol=0.01)
    assert abs((draws - torch.tensor(GROUP1)).std() - 0.3) < 0.01


def test_action_acts_only_on_decisions_and_is_clipped():
    env = KuramotoEnv(**env_kwargs(batch_size=[2], omega_max=5.0, agent_initial_frequency=4.0))
    up = torch.full((2,), env.action_index(0.5), dtype=torch.int64)
    td = env.reset()
    agent = []
    decisions = []
    for _ in range(30):
        decisions.append(td["decision"][0, 0].item())
        td["action"] = up
        td = env.step(td)["next"]
        agent.append(td["omega"][0, -1].item())
    assert decisions == [i % 10 == 0 for i in range(30)]
    assert agent[:10] == pytest.approx([4.5] * 10)
    assert agent[10:20] == pytest.approx([5.0] * 10)  # 5.5 clipped to omega_max
    assert agent[20:] == pytest.approx([5.0] * 10)


def test_reward_is_order_parameter_and_episode_truncates():
    env = KuramotoEnv(**env_kwargs(batch_size=[2], episode_length_s=0.2))
    td = env.rollout(100, break_when_any_done=True)
    assert td.shape == (2, 20)
    assert td["next", "truncated"][:, -1].all() and not td["next", "done"][:, :-1].any()
    assert not td["next", "terminated"].any()
    assert torch.allclose(td["next", "reward"][..., 0], order_parameter(td["next", "phase"]))
    assert torch.equal(td["next", "reward"], td["next", "r"])
    assert (td["phase"].abs() <= math.pi).all()


# ---------------------------------------------------------------------- resets and seeds
def test_partial_reset_resets_only_masked_envs():
    env = KuramotoEnv(**env_kwargs(batch_size=[4]))
    td = env.reset()
    for _ in range(7):
        td["action"] = env.action_spec.rand()
        td = env.step(td)["next"]
    before = td.clone()
    mask = torch.tensor([[True], [False], [True], [False]])
    td.set("_reset", mask)
    after = env.reset(td)
    kept = ~mask[:, 0]
    for key in ("phase", "omega", "sample", "r"):
        assert torch.equal(after[key][kept], before[key][kept]), key
    assert (after["sample"][mask[:, 0]] == 0).all() and (before["sample"] == 7).all()
    assert not torch.equal(after["phase"][mask[:, 0]], before["phase"][mask[:, 0]])
    assert torch.allclose(after["omega"][mask[:, 0], -1], torch.tensor(sum(GROUP1) / 7))


def test_partial_reset_keeps_sync_observation_of_other_envs(cfg):
    env = make_env(cfg, batch_size=[3])
    td = env.reset()
    for _ in range(5):
        td["action"] = env.action_spec.rand()
        td = env.step(td)["next"]
    before = td.clone()
    td.set("_reset", torch.tensor([[False], [True], [False]]))
    after = env.reset(td)
    assert torch.equal(after["observation"][[0, 2]], before["observation"][[0, 2]])
    assert torch.allclose(after["observation"], sync_observation(after["phase"], after["omega"], -1))


def test_seeding_is_reproducible():
    def run(seed):
        env = KuramotoEnv(**env_kwargs(batch_size=[2], seed=None))
        env.set_seed(seed)
        torch.manual_seed(123)  # the policy's randomness, not the env's
        return env.rollout(50, break_when_any_done=False)

    a, b, c = run(7), run(7), run(8)
    assert torch.equal(a["next", "phase"], b["next", "phase"])
    assert torch.equal(a["next", "omega"], b["next", "omega"])
    assert not torch.equal(a["next", "phase"], c["next", "phase"])
    e1, e2 = KuramotoEnv(**env_kwargs(seed=3)), KuramotoEnv(**env_kwargs(seed=3))
    assert torch.equal(e1.reset()["phase"], e2.reset()["phase"])


# ---------------------------------------------------------------------- bad configs
@pytest.mark.parametrize(
    ("overrides", "key"),
    [
        (dict(dt=0.0), "env.dt"),
        (dict(dt=-0.01), "env.dt"),
        (dict(control_period=0.015), "env.control_period"),
        (dict(control_period=0.0), "env.control_period"),
        (dict(episode_length_s=30.05), "env.episode_length_s"),
        (dict(natural_frequencies=[]), "env.natural_frequencies"),
        (dict(adjacency=[[0.0, 1.0], [1.0, 0.0]]), "env.adjacency"),
        (dict(adjacency="star"), "env.adjacency"),
        (dict(controlled=8), "env.controlled"),
        (dict(controlled=-9), "env.controlled"),
        (dict(omega_min=3.0, omega_max=3.0), "env.omega_min"),
        (dict(actions=[]), "env.actions"),
        (dict(integrator="rk45"), "env.integrator"),
    ],
)
def test_bad_config_raises_naming_the_key(overrides, key):
    with pytest.raises(PhaseRLError, match=key.replace(".", r"\.")):
        KuramotoEnv(**env_kwargs(**overrides))


def test_bad_config_through_hydra(cfg):
    cfg.env.control_period = 0.025
    with pytest.raises(PhaseRLError, match="env.control_period"):
        make_env(cfg, batch_size=[2])


# ---------------------------------------------------------------------- SyncObservation
def test_sync_observation_by_hand():
    # agent (last) at π/4, others at 0, π/2, π: q = mean e^{j(π/4 - θ_j)} = (e^{jπ/4} + e^{-jπ/4} + e^{-j3π/4}) / 3
    #   = (√2/2 - j√2/2) / 3  →  arg q = -π/4, |q| = 1/3
    phase = torch.tensor([[0.0, math.pi / 2, math.pi, math.pi / 4]])
    omega = torch.tensor([[1.0, 2.0, 3.0, 4.5]])
    obs = sync_observation(phase, omega, -1)
    assert torch.allclose(obs, torch.tensor([[-math.pi / 4, 2 / 3, 4.5]]), atol=1e-6)
    # controlled in the middle, all others in phase with it → arg q = 0, 1 - |q| = 0
    phase = torch.tensor([[0.3, 0.3, 0.3]])
    assert torch.allclose(sync_observation(phase, torch.tensor([[1.0, 7.0, 2.0]]), 1), torch.tensor([[0.0, 0.0, 7.0]]),
                          atol=1e-6)
    # the agent leads a synchronous pair by 0.5 rad → arg q = +0.5
    phase = torch.tensor([[1.0, 1.0, 1.5]])
    assert sync_observation(phase, torch.ones(1, 3), -1)[0, 0].item() == pytest.approx(0.5, abs=1e-6)


def test_sync_observation_reads_the_configured_key():
    t = SyncObservation(phase_key="phase_est", controlled=-1)
    td = TensorDict(
        {"phase": torch.zeros(2, 4), "phase_est": torch.tensor([[0.0, math.pi / 2, math.pi, math.pi / 4]] * 2),
         "omega": torch.full((2, 4), 4.0)},
        batch_size=[2],
    )
    out = t(td)
    assert torch.allclose(out["observation"][:, 0], torch.full((2,), -math.pi / 4), atol=1e-6)


def test_sync_observation_on_reset_and_step(cfg):
    env = make_env(cfg, batch_size=[3])
    td = env.reset()
    assert torch.allclose(td["observation"], sync_observation(td["phase"], td["omega"], -1))
    traj = env.rollout(12)
    assert torch.allclose(traj["next", "observation"], sync_observation(traj["next", "phase"], traj["next", "omega"], -1))
    assert torch.equal(traj["next", "observation"][..., 2], traj["next", "omega"][..., -1])


# ---------------------------------------------------------------------- PhaseNoise
def test_phase_noise_perturbs_what_the_agent_sees_and_not_the_dynamics(cfg):
    """make_env(phase_noise=σ) (trainer.dqn.phase_noise): SyncObservation reads phase + N(0, σ)
    (wrapped); the env's own phases, and so its trajectory under the same actions, are those of
    the exact chain."""
    noisy = make_env(cfg, batch_size=[64], seed=5, phase_noise=0.1)
    exact = make_env(cfg, batch_size=[64], seed=5)
    action = TensorDict({"action": zero_action(noisy, 64)}, batch_size=[64])
    runs = [env.rollout(30, policy=lambda td: td.update(action)) for env in (noisy, exact)]
    torch.testing.assert_close(runs[0]["next", "phase"], runs[1]["next", "phase"])
    error = wrap(runs[0]["next", "phase_noisy"] - runs[0]["next", "phase"])
    assert error.std().item() == pytest.approx(0.1, rel=0.05) and abs(error.mean().item()) < 0.005
    assert runs[0]["next", "phase_noisy"].abs().max() <= math.pi
    torch.testing.assert_close(runs[0]["next", "observation"],
                               sync_observation(runs[0]["next", "phase_noisy"], runs[0]["next", "omega"], -1))
    assert "phase_noisy" not in runs[1].keys(True)
    check_env_specs(noisy)


def test_phase_noise_is_not_the_envs_frequency_noise(cfg):
    """The agent's observation noise and the env's process noise are independent draws: a
    generator seeded like the env's would repeat its frequency noise a sample or so apart (the
    DQN's training env is seeded cfg.seed: 407 of these 480 draws did before noise_seed)."""
    env = make_env(cfg, batch_size=[2], phase_noise=0.1)
    run = env.rollout(30, policy=lambda td: td.update({"action": zero_action(env, 2)}))
    observation_noise = wrap(run["next", "phase_noisy"] - run["next", "phase"]) / 0.1
    mu = torch.tensor(cfg.env.natural_frequencies)
    frequency_noise = (run["next", "omega"][..., :7] - mu) / cfg.env.sigma_omega
    distance = (observation_noise.reshape(-1, 1) - frequency_noise.reshape(1, -1)).abs().min(1).values
    # float32 leaves ~5e-6 of a draw; two independent draws come this close by chance ~2 times in 480
    assert (distance < 2e-5).sum().item() < 12


def test_phase_noise_is_fresh_every_sample_and_reproducible(cfg):
    from phase_rl.transforms.phase_noise import PhaseNoise

    td = TensorDict({"phase": torch.zeros(2, 8)}, batch_size=[2])
    draws = [PhaseNoise(0.1, seed=3)(td.clone())["phase_noisy"] for _ in range(2)]
    torch.testing.assert_close(draws[0], draws[1])  # the same seed, the same draw
    t = PhaseNoise(0.1, seed=3)
    assert not torch.equal(t(td.clone())["phase_noisy"], t(td.clone())["phase_noisy"])
    with pytest.raises(ValueError, match="sigma"):
        PhaseNoise(-0.1)
