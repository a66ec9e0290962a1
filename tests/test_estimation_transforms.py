"""The closed-loop chain MotionSynthesis -> CalibrationBuffer -> PhaseEstimator inside the env."""

import pytest
import torch
from helpers import untrained
from torchrl.envs import Compose, TransformedEnv, check_env_specs

from phase_rl.envs.kuramoto import KuramotoEnv
from phase_rl.serving.step import estimate_offline
from phase_rl.signal.circular import circular_error
from phase_rl.signal.motion import motion_from_phase, reference_parameters
from phase_rl.transforms.estimation import (
    CalibrationBuffer,
    MotionSynthesis,
    PhaseEstimator,
)
from phase_rl.transforms.hold import HoldUntilObserved
from phase_rl.transforms.sync_observation import SyncObservation

GROUP1 = dict(natural_frequencies=[4.2568, 4.3143, 4.6691, 4.2951, 4.3623, 2.9433, 4.2184], coupling=1.25 / 7)
ALPHA, BETA = torch.tensor([0.0, 0.0, 1.2]), torch.tensor([0.15, 0.03, 0.0])


def chain_env(batch, estimator, samples=3, backend="torch", agent_phase_key=None):
    base = KuramotoEnv(batch_size=[batch], seed=3, **GROUP1)
    chain = Compose(
        MotionSynthesis(ALPHA, BETA, noise_m=0.001, seed=1),
        CalibrationBuffer(samples),
        PhaseEstimator(estimator, backend=backend),
        SyncObservation(phase_key="phase_est", agent_phase_key=agent_phase_key),
    )
    return TransformedEnv(base, chain)


def sequence(td, key):
    """The values a transform saw: the reset sample, then every step's next sample."""
    return torch.cat([td[key][:, :1], td["next", key]], 1)


def test_specs_of_the_full_chain():
    for batch in (1, 4):
        check_env_specs(chain_env(batch, untrained()))
        check_env_specs(chain_env(batch, untrained(), agent_phase_key="phase"))
        with_hold = chain_env(batch, untrained())
        with_hold.append_transform(HoldUntilObserved(hold=5))
        check_env_specs(with_hold)


def test_the_agent_holds_its_frequency_until_every_oscillator_is_estimated():
    """Decisions come every 10 samples; the first estimates after l + w = 13 samples."""
    always_faster = lambda td: td.set("action", torch.full(td.batch_size, 10))  # Δω = +0.5 rad/s
    trajectories = {}
    for hold in (False, True):
        env = chain_env(2, untrained())
        if hold:
            env.append_transform(HoldUntilObserved(hold=5))  # Δω = 0
        trajectories[hold] = env.rollout(45, always_faster)
    for hold, td in trajectories.items():
        agent = td["next", "omega"][..., -1]  # [B, T]
        start = td["omega"][:, 0, -1]
        assert (td["action"] == 10).all()  # the rollout keeps the policy's choice
        if hold:
            valid = td["phase_est_valid"].all(-1)
            assert not valid[:, 10].any() and valid[:, 20].all()
            torch.testing.assert_close(agent[:, :20], start.unsqueeze(-1).expand(-1, 20))  # decisions 0, 10: held
            torch.testing.assert_close(agent[:, 20], start + 0.5)  # decision 20: the first on estimates
            torch.testing.assert_close(agent[:, 39], start + 1.0)  # decisions 20, 30
        else:
            torch.testing.assert_close(agent[:, 0], start + 0.5)  # acts on the placeholder
            torch.testing.assert_close(agent[:, 39], start + 2.0)  # decisions 0, 10, 20, 30


@pytest.mark.parametrize("backend", ["torch", pytest.param("compile", marks=pytest.mark.slow),
                                     pytest.param("onnxruntime", marks=pytest.mark.slow)])
@pytest.mark.parametrize("samples", [3, 60])  # the priors' start; a start from the buffer's statistics
def test_phase_estimator_in_the_env_equals_the_offline_evaluation(backend, samples):
    if backend == "onnxruntime":
        pytest.importorskip("onnxruntime")
    estimator = untrained()
    env = chain_env(2, estimator, samples=samples, backend=backend)
    td = env.rollout(150)
    positions = sequence(td, "position")  # [B, T, M, 3]
    b, t, m, _ = positions.shape
    offline, _ = estimate_offline(estimator, positions.permute(0, 2, 1, 3).reshape(b * m, t, 3).double(), samples)
    offline = offline.reshape(b, m, t).permute(0, 2, 1)
    online, valid = sequence(td, "phase_est"), sequence(td, "phase_est_valid")
    assert valid[:, samples + 17:].all() and not valid[:, : samples + 9].any()
    torch.testing.assert_close(online[valid], offline[valid], atol=1e-5, rtol=0)
    assert (online[~valid] == 0).all()


@pytest.mark.parametrize("backend", ["torch", pytest.param("compile", marks=pytest.mark.slow)])
def test_partial_reset_resets_only_the_masked_env(backend):
    env = chain_env(2, untrained(), backend=backend)
    td = env.reset()
    for _ in range(30):
        td = env.step_and_maybe_reset(td.set("action", torch.zeros(2, dtype=torch.long)))[1]
    calibration, estimator = env.transform[1], env.transform[2]
    before = estimator.step.view(estimator.state)
    run_before, hidden_before = before.run.clone(), before.hidden.clone()  # (the torch backend resets in place)
    counts_before = calibration.count.clone()
    mask = torch.tensor([[True], [False]])
    env.reset(td.set("_reset", mask))
    assert (calibration.count[0] == 1).all() and torch.equal(calibration.count[1], counts_before[1])
    m = calibration.count.shape[1]
    after = estimator.step.view(estimator.state)
    assert (run_before[:m] > 0).all() and (after.run[:m] == 0).all() and torch.equal(after.run[m:], run_before[m:])
    assert (after.hidden[:, :m] == 0).all() and torch.equal(after.hidden[:, m:], hidden_before[:, m:])


def test_a_refilled_buffer_starts_only_its_own_running_statistics():
    """The running statistics start from a buffer's statistics once, when it fills: after a
    partial reset, the refilled env's oscillators, never those of the env that ran on."""
    env = chain_env(2, untrained(), samples=40)
    estimator = env.transform[2]
    starts = []
    with_frame = estimator.step.with_frame

    def recorded(state, frame, start=None, where=None):
        starts.append(where.view(2, -1).clone())
        return with_frame(state, frame, start, where)

    estimator.step.with_frame = recorded
    td = env.reset()
    for step in range(100):
        if step == 50:
            td = env.reset(td.set("_reset", torch.tensor([[True], [False]])))
        td = env.step_and_maybe_reset(td.set("action", torch.zeros(2, dtype=torch.long)))[1]
    started = [where for where in starts if where.any()]
    assert len(started) == 2
    assert started[0].all()  # both envs' buffers filled together
    assert started[1][0].all() and not started[1][1].any()  # then env 0's alone


def test_motion_synthesis_follows_the_reference_shape():
    t = torch.arange(0, 20, 0.01)
    reference = torch.stack([0.2 * torch.cos(t), 0.05 * torch.sin(t), 0.01 * torch.cos(2 * t)], -1) + torch.tensor([1.0, 2.0, 0.5])
    alpha, beta = reference_parameters(reference.double())
    torch.testing.assert_close(beta[:2], torch.tensor([0.2, 0.05 / 3], dtype=torch.float64), atol=2e-3, rtol=0)
    phase = torch.linspace(-3, 3, 7)
    x = motion_from_phase(phase, alpha, beta, noise=0.0)
    recovered = torch.atan2((x[:, 1] - alpha[1].float()) / beta[1].float(), (x[:, 0] - alpha[0].float()) / beta[0].float())
    assert circular_error(recovered, phase).max() < 1e-5


def test_a_known_agent_phase_replaces_only_the_agents_estimate_in_the_observation():
    """transforms=estimated_phase_known_agent: θ_a is the env's, the others' are estimated; the estimates
    themselves (and so the phase error of every oscillator) are the same as without it."""
    from phase_rl.transforms.sync_observation import sync_observation

    estimated, known = (chain_env(2, untrained(), agent_phase_key=key).rollout(40) for key in (None, "phase"))
    torch.testing.assert_close(known["next", "phase_est"], estimated["next", "phase_est"], atol=0, rtol=0)
    phase, phase_est, omega = known["next", "phase"], known["next", "phase_est"], known["next", "omega"]
    mixed = torch.cat([phase_est[..., :-1], phase[..., -1:].to(phase_est.dtype)], -1)
    torch.testing.assert_close(known["next", "observation"], sync_observation(mixed, omega, -1), atol=1e-6, rtol=0)
    assert not torch.allclose(known["next", "observation"][:, 20:], estimated["next", "observation"][:, 20:])


@pytest.mark.slow  # AOTInductor compiles
@pytest.mark.parametrize("hold, agent_phase_key", [(False, None), (True, None), (True, "phase")])
def test_compiled_decision_decides_as_the_chain_and_the_actor(hold, agent_phase_key):
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from phase_rl.modules.qnet import load_agent, shipped_checkpoint
    from phase_rl.transforms.decision import CompiledDecision

    actor = load_agent(shipped_checkpoint("group1"))
    chained, fused = (chain_env(2, untrained(), backend="compile", agent_phase_key=agent_phase_key) for _ in range(2))
    if hold:
        for env in (chained, fused):
            env.append_transform(HoldUntilObserved(hold=5))
    decision = CompiledDecision(fused, actor)
    held = 0
    base_keys = list(fused.base_env.observation_spec.keys())
    compared = 0
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td, sample = chained.reset(), fused.reset()
        action = actor(sample.clone())["action"]  # the reset's output is transformed already
        for step in range(120):
            decided = actor(td)
            applied = chained.transform[-1].inv(decided)["action"] if hold else decided["action"]  # what the env does
            held += int((applied != decided["action"]).sum())
            if step > 0:
                torch.testing.assert_close(decision.observation, decided["observation"], atol=1e-5, rtol=0)
                top2 = decided["action_value"].topk(2, -1).values
                clear = (top2[:, 0] - top2[:, 1]) > 1e-4  # a near-tie may go either way at float precision
                assert torch.equal(action[clear], applied[clear])
                compared += int(clear.sum())
            td = chained.step(decided)["next"]
            sample = fused.base_env.step(sample.select(*base_keys).set("action", applied))["next"]
            action = decision(sample)
    assert decision._compiled, "the buffers filled, so the fused graph ran"
    assert compared > 200 and (held > 0) == hold
    phases = [t.step.view(t.state).phase for t in (chained.transform[2], fused.transform[2])]
    torch.testing.assert_close(phases[1], phases[0], atol=1e-5, rtol=0)


def test_compiled_decision_refuses_another_chain():
    from phase_rl.errors import PhaseRLError
    from phase_rl.modules.qnet import load_agent, shipped_checkpoint
    from phase_rl.transforms.decision import CompiledDecision

    with pytest.raises(PhaseRLError, match="transforms.backend=compile"):
        CompiledDecision(chain_env(1, untrained(), backend="torch"), load_agent(shipped_checkpoint("group1")))
    true_phase = TransformedEnv(KuramotoEnv(batch_size=[1], seed=3, **GROUP1), SyncObservation())
    with pytest.raises(PhaseRLError, match=r"cannot fuse transform 0 \(SyncObservation\)"):
        CompiledDecision(true_phase, load_agent(shipped_checkpoint("group1")))


def test_the_noise_streams_of_an_env_are_its_own_and_reproducible():
    """build_chain(cfg, seed): the motion's and the phase noise's generators are
    seeded from the env's seed, each with a stream of its own (noise_seed), so none repeats
    the env's draws or another's, and the same seed gives the same streams."""
    from types import SimpleNamespace

    from helpers import composed

    from phase_rl.evaluation.closed_loop import with_transforms
    from phase_rl.factories import build_chain
    from phase_rl.transforms.phase_noise import PhaseNoise

    cfg = composed("+experiment=closed_loop")
    chain = with_transforms(cfg, SimpleNamespace(artifacts={}), cfg.env, "estimated_phase")

    def draws(seed):
        noisy = [t for t in build_chain(chain, seed, phase_noise=0.1) if isinstance(t, (MotionSynthesis, PhaseNoise))]
        assert [type(t) for t in noisy] == [MotionSynthesis, PhaseNoise]
        env_stream = torch.randn(400, generator=torch.Generator().manual_seed(seed))
        return [env_stream] + [torch.randn(400, generator=t.generator) for t in noisy]

    streams = draws(1000)
    for i in range(3):
        for j in range(i + 1, 3):  # not one value of 400 repeated (chance: ~0.05)
            assert (streams[i].reshape(-1, 1) - streams[j].reshape(1, -1)).abs().min() > 1e-6
    for again, first in zip(draws(1000), streams):
        torch.testing.assert_close(again, first, atol=0, rtol=0)
    assert not torch.equal(draws(2000)[1], streams[1])


def stroke_table(oscillators=8, samples=1024):
    from phase_rl.data.config import SyntheticConfig
    from phase_rl.data.synthetic import stroke_waveforms

    return torch.from_numpy(stroke_waveforms(SyntheticConfig(seed=5), 1, oscillators, samples))


def test_strokes_with_a_cosine_table_are_the_ellipse_and_human_like_ones_are_not():
    from phase_rl.signal.motion import ellipse_from_phase, stroke_from_phase

    grid = torch.arange(4096, dtype=torch.float64) * 2 * torch.pi / 4096
    ellipse_table = torch.stack([torch.cos(grid), torch.sin(grid)]).expand(8, 2, 4096)
    phase = torch.rand(6, 8, dtype=torch.float64) * 40 - 20
    alpha, beta = ALPHA.double(), BETA.double()
    assert torch.allclose(stroke_from_phase(phase, alpha, beta, ellipse_table), ellipse_from_phase(phase, alpha, beta), atol=1e-6)
    strokes = stroke_from_phase(phase, alpha, beta, stroke_table().double())
    assert (strokes - ellipse_from_phase(phase, alpha, beta)).abs().amax() > 0.01 * float(BETA[0])
    assert torch.allclose(strokes[..., 2], alpha[2].expand(6, 8))  # the ellipse's plane


def test_the_chain_runs_with_strokes_and_with_the_streaming_phase_portrait():
    from phase_rl.errors import PhaseRLError
    from phase_rl.modules.qnet import load_agent, shipped_checkpoint
    from phase_rl.transforms.baseline import BaselineEstimator
    from phase_rl.transforms.decision import CompiledDecision

    base = KuramotoEnv(batch_size=[2], seed=3, **GROUP1)
    flat = torch.tensor([0.15, 0.005, 0.0])  # the loop's reference: beta_y = range(y) / 6, a flat ellipse
    env = TransformedEnv(base, Compose(
        MotionSynthesis(ALPHA, flat, noise_m=0.0001, seed=1, waveform=stroke_table()),
        CalibrationBuffer(3),
        BaselineEstimator("phase_portrait", rate=100.0),
        SyncObservation(phase_key="phase_est"),
        HoldUntilObserved(hold=5),
    ))
    check_env_specs(env)
    td = env.rollout(600, break_when_any_done=False)
    valid = td["next", "phase_est_valid"]
    assert not valid[:, :200].any() and valid[:, 300:].all()  # l = 3, then the portrait's 2 s warm-up
    error = circular_error(td["next", "phase_est"].double(), td["next", "phase"].double())[:, 300:]
    assert error.mean() < 0.5  # it tracks the strokes' phase (their waveform biases it)
    with pytest.raises(PhaseRLError, match="human-like strokes"):
        CompiledDecision(TransformedEnv(KuramotoEnv(batch_size=[1], seed=3, **GROUP1), Compose(
            MotionSynthesis(ALPHA, BETA, noise_m=0.0, waveform=stroke_table()), CalibrationBuffer(3),
            PhaseEstimator(untrained()), SyncObservation(phase_key="phase_est"))),
            load_agent(shipped_checkpoint("group1")))
