"""The ``dqn`` stage: a DQN agent that steers one oscillator of a Kuramoto network to synchrony.

The loop is the one of TorchRL's own DQN examples, written out:

    collect (every 0.01 s sample) → keep the decision transitions → extend the replay buffer
    → n gradient updates → target-network update → log → collector.update_policy_weights_()

The env steps at every sample (so phase-estimation transforms see every sample); the
action only acts on decision samples (every ``control_period``). The DQN learns from
decision transitions: ``decision_transitions`` turns each control period of the collected
batch into one (s, a, r̄, s') with r̄ the mean of r over the period's samples and s' the
state at the next decision.

Every ``eval_every_frames`` the greedy agent is validated (⟨r⟩ over ``eval_trials`` runs of
``eval_duration_s`` on ``eval_seed``, seeds the evaluation stage never uses) and the agent
with the best validation ⟨r⟩ is the one saved.
"""

from __future__ import annotations

import copy
import functools
import logging
import math
import time
from pathlib import Path

import torch
import tqdm
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import Categorical, LazyTensorStorage, RandomSampler, TensorDictReplayBuffer
from torchrl.modules import EGreedyModule
from torchrl.objectives import DQNLoss, HardUpdate, SoftUpdate
from torchrl.record.loggers import get_logger

from phase_rl.envs import make_env
from phase_rl.envs.kuramoto import make_worker_env, resolve_device
from phase_rl.errors import PhaseRLError
from phase_rl.modules.qnet import make_qvalue_actor, save_agent
from phase_rl.run import Run

log = logging.getLogger("phase_rl")


def decision_transitions(batch: TensorDictBase, samples_per_decision: int) -> TensorDict:
    """One transition per control period of a collected batch [N, T] (T a multiple of K).

    Returns a TensorDict [N, T / K] with ``observation`` and ``action`` of the decision
    sample, ``("next", "reward")`` the mean reward over the K samples of the period, and
    ``("next", ...)`` observation / done / terminated / truncated after its last sample.
    """
    k = samples_per_decision
    n, t = batch.shape
    if t % k:
        raise PhaseRLError(f"trainer.dqn: {t} samples per env and batch is not a multiple of the {k} of a decision")
    chunks = batch.reshape(n, t // k, k)
    if not bool(chunks["decision"][:, :, 0].all()):
        raise PhaseRLError("trainer.dqn: collected batch is not aligned with decisions (decision flag missing)")
    if k > 1 and bool(chunks["next", "done"][:, :, :-1].any()):
        raise PhaseRLError("trainer.dqn: an episode ended inside a control period")
    first, last = chunks[:, :, 0], chunks[:, :, -1]
    nxt = last["next"]
    return TensorDict(
        {
            "observation": first["observation"],
            "action": first["action"],
            "next": {
                "observation": nxt["observation"],
                "reward": chunks["next", "reward"].mean(dim=2),
                "done": nxt["done"],
                "terminated": nxt["terminated"],
                "truncated": nxt["truncated"],
            },
        },
        batch_size=[n, t // k],
    )


def validate(env, actor, duration_s: float, seed: int) -> float:
    """⟨r⟩ of the greedy actor over ``env``'s batch, from a reset seeded ``seed`` (validation seeds)."""
    from phase_rl.trainers.dqn_eval import rollout, time_averaged_r

    return time_averaged_r(rollout(env, actor, duration_s, seed)).mean().item()


def _logger(kind: str, run: Run):
    if not kind:
        return None
    if kind == "tensorboard":
        try:
            import tensorboard  # noqa: F401
        except ImportError:
            log.warning("tensorboard is not installed: logging to CSV")
            kind = "csv"
    return get_logger(kind, logger_name=str(run.path("logs")), experiment_name="dqn")


def worker_seeds(seed: int, num_collectors: int) -> list[int]:
    """The env seed of each collector worker: ``seed`` for one process (the single-process
    run is unchanged), else ``seed + 1_000_003 * (i + 1)`` (distinct, deterministic)."""
    if num_collectors == 1:
        return [int(seed)]
    return [int(seed) + 1_000_003 * (i + 1) for i in range(num_collectors)]


def make_collector(cfg: DictConfig, env, policy, device: torch.device) -> Collector:
    """The collector of ``trainer.dqn``: one process over ``env`` (``num_collectors = 1``) or
    ``num_collectors`` worker processes, each with its own batched env of num_envs / N envs
    seeded by ``worker_seeds``; batches [num_envs, T] either way (workers concatenated on
    the env dimension), ``frames_per_batch`` frames in all per batch."""
    dcfg = cfg.trainer.dqn
    common = dict(
        frames_per_batch=dcfg.frames_per_batch,
        total_frames=dcfg.total_frames,
        init_random_frames=dcfg.init_random_frames,
        device=device,
        auto_register_policy_transforms=False,  # the policy is memoryless: no InitTracker needed
    )
    n = int(dcfg.num_collectors)
    if n == 1:
        return Collector(env, policy, **common)
    # picklable env constructors: a top-level function over a plain dict (no DictConfig, no lambda)
    plain = OmegaConf.to_container(cfg, resolve=True)
    fns = [functools.partial(make_worker_env, plain, dcfg.num_envs // n, str(device), s)
           for s in worker_seeds(cfg.seed, n)]
    return Collector(fns, policy, num_collectors=n, sync=True, cat_results=0,
                     num_threads=int(dcfg.collector_threads) if dcfg.collector_threads else None, **common)


def train_dqn(cfg: DictConfig, run: Run) -> Path:
    """Train a DQN agent on ``cfg.env``; writes ``dqn/agent.pt`` (and ``trainer.dqn.checkpoint``)."""
    dcfg = cfg.trainer.dqn
    device = resolve_device(cfg.device)
    num_collectors = int(dcfg.num_collectors)
    if num_collectors < 1 or dcfg.num_envs % num_collectors:
        raise PhaseRLError(
            f"trainer.dqn.num_collectors: {dcfg.num_collectors} must be >= 1 and divide num_envs ({dcfg.num_envs})"
        )
    torch.manual_seed(cfg.seed)
    env = make_env(cfg, batch_size=[dcfg.num_envs], device=device, seed=cfg.seed)
    base = env.base_env
    k = base.samples_per_decision
    if dcfg.frames_per_batch % dcfg.num_envs or (dcfg.frames_per_batch // dcfg.num_envs) % k:
        raise PhaseRLError(
            f"trainer.dqn.frames_per_batch: {dcfg.frames_per_batch} must be num_envs ({dcfg.num_envs}) x a multiple "
            f"of the {k} samples of a decision"
        )
    if dcfg.target_update not in ("soft", "hard"):
        raise PhaseRLError(f"trainer.dqn.target_update: {dcfg.target_update!r} is not 'soft' or 'hard'")
    decisions_per_batch = dcfg.frames_per_batch // k
    updates_per_batch = max(1, round(dcfg.replay_ratio * decisions_per_batch / dcfg.batch_size))

    # --- modules: greedy actor, exploration, loss, target updater, optimiser
    # (all on ``device``: the actor, the exploration's eps buffers, the loss and its target net)
    n_actions = len(base.action_values)
    actor = make_qvalue_actor(n_actions, dcfg.hidden_sizes, spec=Categorical(n_actions, device=device)).to(device)
    greedy = EGreedyModule(
        # unbatched with several workers: their envs hold num_envs / N envs, not num_envs
        env.action_spec if num_collectors == 1 else Categorical(n_actions, device=device),
        eps_init=float(dcfg.eps_init),
        eps_end=float(dcfg.eps_end),
        annealing_num_steps=dcfg.annealing_frames,
    ).to(device)
    policy = TensorDictSequential(actor, greedy)
    loss_module = DQNLoss(
        actor,
        loss_function=dcfg.loss_function,
        delay_value=True,
        double_dqn=dcfg.double_dqn,
        action_space="categorical",
    )
    loss_module.make_value_estimator(gamma=dcfg.gamma)
    loss_module.to(device)
    if dcfg.target_update == "soft":
        target_updater = SoftUpdate(loss_module, tau=dcfg.tau)
    else:
        target_updater = HardUpdate(loss_module, value_network_update_interval=dcfg.hard_update_interval)
    optimizer = torch.optim.Adam(loss_module.parameters(), lr=dcfg.lr)

    # --- data: collector over the batched env, replay buffer of decision transitions
    collector = make_collector(cfg, env, policy, device)
    replay_buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(dcfg.buffer_size, device=device),
        sampler=RandomSampler(),
        batch_size=dcfg.batch_size,
    )
    logger = _logger(dcfg.logger, run)
    validation_env = None
    if dcfg.eval_every_frames:
        # validation episodes last eval_duration_s whatever env.episode_length_s training uses
        val_cfg = OmegaConf.create(OmegaConf.to_container(cfg, resolve=True))
        val_cfg.env.episode_length_s = float(dcfg.eval_duration_s)
        validation_env = make_env(val_cfg, batch_size=[dcfg.eval_trials], device=device, seed=dcfg.eval_seed)
    best = {"r": -math.inf, "frames": 0, "state_dict": None}
    next_eval = dcfg.eval_every_frames

    frames = 0
    updates = 0
    start = time.perf_counter()
    progress = tqdm.tqdm(total=dcfg.total_frames, disable=not cfg.progress, desc=f"dqn {base.name}", unit="frame")
    r_recent = float("nan")
    for i, data in enumerate(collector):
        if data.batch_dims != 2:  # [workers, envs per worker, T] if a backend stacks the workers
            data = data.reshape(-1, data.shape[-1])
        frames += data.numel()
        progress.update(data.numel())
        transitions = decision_transitions(data, k)
        replay_buffer.extend(transitions.reshape(-1))
        greedy.step(data.numel())

        losses = []
        if frames >= dcfg.init_random_frames:
            for _ in range(updates_per_batch):
                sample = replay_buffer.sample()
                loss = loss_module(sample)["loss"]
                optimizer.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(loss_module.parameters(), dcfg.max_grad_norm)
                optimizer.step()
                target_updater.step()
                losses.append(loss.detach())
                updates += 1

        r_recent = transitions["next", "reward"].mean().item()
        if logger is not None and i % dcfg.log_every == 0:
            logger.log_scalar("train/r_mean", r_recent, step=frames)
            logger.log_scalar("train/epsilon", greedy.eps.item(), step=frames)
            logger.log_scalar("train/updates", updates, step=frames)
            logger.log_scalar("train/fps", frames / (time.perf_counter() - start), step=frames)
            if losses:
                logger.log_scalar("train/loss", torch.stack(losses).mean().item(), step=frames)
        if validation_env is not None and (frames >= next_eval or frames >= dcfg.total_frames):
            next_eval += dcfg.eval_every_frames
            r_val = validate(validation_env, actor, dcfg.eval_duration_s, dcfg.eval_seed)
            if r_val > best["r"]:
                best = {"r": r_val, "frames": frames, "state_dict": copy.deepcopy(actor.state_dict())}
            if logger is not None:
                logger.log_scalar("eval/r_mean", r_val, step=frames)
            log.info("dqn %s: %d frames, validation <r> = %.4f (best %.4f at %d)", base.name, frames, r_val,
                     best["r"], best["frames"])
        progress.set_postfix(r=f"{r_recent:.3f}", eps=f"{greedy.eps.item():.2f}")
        collector.update_policy_weights_()
    progress.close()
    collector.shutdown()
    seconds = time.perf_counter() - start
    if best["state_dict"] is not None:
        actor.load_state_dict(best["state_dict"])  # the agent with the best validation <r>

    extra = {"frames": frames, "seed": int(cfg.seed), "saved_at_frames": best["frames"] or frames,
             "validation_r_mean": best["r"] if best["state_dict"] is not None else None}
    checkpoint = dict(
        actions=base.action_values,
        hidden_sizes=dcfg.hidden_sizes,
        env_name=base.name,
        env_config=OmegaConf.to_container(cfg.env, resolve=True),
        trainer_config=OmegaConf.to_container(dcfg, resolve=True),
        extra=extra,
    )
    path = save_agent(run.path("dqn", f"agent_{base.name}.pt"), actor, **checkpoint)
    if dcfg.checkpoint:
        log.info("checkpoint copied to %s", save_agent(dcfg.checkpoint, actor, **checkpoint))
    run.artifacts.setdefault("dqn_checkpoints", {})[base.name] = path
    run.record(
        {
            "dqn": {
                base.name: {
                    "frames": frames,
                    "decisions": frames // k,
                    "updates": updates,
                    "num_collectors": num_collectors,
                    "train_seconds": round(seconds, 2),
                    "final_train_r_mean": r_recent if math.isfinite(r_recent) else None,
                    "validation_r_mean": extra["validation_r_mean"],
                    "saved_at_frames": extra["saved_at_frames"],
                    "checkpoint": str(path),
                }
            }
        }
    )
    log.info("dqn %s: %d frames in %.1f s, checkpoint %s", base.name, frames, seconds, path)
    return path
