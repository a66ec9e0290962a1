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

Every ``save_every_frames`` (at collection boundaries) the whole training state is saved to
``dqn/training_state_<env>.pt``; ``resume=true`` continues from it (docs/dqn.md, "Resuming
training": bit for bit with one collector process).
"""

from __future__ import annotations

import copy
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import tqdm
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import (
    Categorical,
    LazyTensorStorage,
    RandomSampler,
    TensorDictReplayBuffer,
)
from torchrl.modules import EGreedyModule
from torchrl.objectives import DQNLoss, HardUpdate, SoftUpdate
from torchrl.record.loggers import get_logger

from phase_rl.device import resolve_device
from phase_rl.errors import PhaseRLError
from phase_rl.factories import make_env, worker_env_fns
from phase_rl.modules.qnet import make_qvalue_actor, save_agent
from phase_rl.run import Run
from phase_rl.trainers.checkpointing import (
    capture_rng,
    check_config,
    config_sections,
    load_training_state,
    restore_logger,
    restore_rng,
    save_training_state,
    training_state_path,
)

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
    from phase_rl.evaluation.dqn_eval import rollout, time_averaged_r

    return time_averaged_r(rollout(env, actor, duration_s, seed)).mean().item()


def _logger(kind: str | None, run: Run):
    if not kind:
        return None
    if kind == "tensorboard":
        try:
            import tensorboard  # noqa: F401
        except ImportError:
            log.warning("tensorboard is not installed: logging to CSV")
            kind = "csv"
    return get_logger(str(kind), logger_name=str(run.path("logs")), experiment_name="dqn")


def worker_seeds(seed: int, num_collectors: int) -> list[int]:
    """The env seed of each collector worker: ``seed`` for one process (the single-process
    run is unchanged), else ``seed + 1_000_003 * (i + 1)`` (distinct, deterministic)."""
    if num_collectors == 1:
        return [int(seed)]
    return [int(seed) + 1_000_003 * (i + 1) for i in range(num_collectors)]


def make_collector(cfg: DictConfig, env, policy, device: torch.device, done_frames: int = 0) -> Collector:
    """The collector of ``trainer.dqn``: one process over ``env`` (``num_collectors = 1``) or
    ``num_collectors`` worker processes, each with its own batched env of num_envs / N envs
    seeded by ``worker_seeds``; batches [num_envs, T] either way (workers concatenated on
    the env dimension), ``frames_per_batch`` frames in all per batch.

    ``done_frames``: the frames a resumed run has collected already; the collector collects
    the rest, with random actions only for what is left of ``init_random_frames`` (and the
    workers' envs seeded from ``seed + done_frames``: not the episodes of the first start)."""
    dcfg = cfg.trainer.dqn
    common = dict(
        frames_per_batch=dcfg.frames_per_batch,
        total_frames=dcfg.total_frames - done_frames,
        init_random_frames=max(0, dcfg.init_random_frames - done_frames),
        device=device,
        auto_register_policy_transforms=False,  # the policy is memoryless: no InitTracker needed
    )
    n = int(dcfg.num_collectors)
    if n == 1:
        return Collector(env, policy, **common)
    fns = worker_env_fns(cfg, dcfg.num_envs // n, device, worker_seeds(cfg.seed + done_frames, n),
                         float(dcfg.phase_noise))
    return Collector(fns, policy, num_collectors=n, sync=True, cat_results=0,
                     num_threads=int(dcfg.collector_threads) if dcfg.collector_threads else None, **common)

# ---------------------------------------------------------------------- training state (resume=true)
# what a DQN training state belongs to (a resumed run must have the same)
STATE_SECTIONS = ["seed", "data", "model", "env", "transforms", "trainer.dqn"]

def env_state(env) -> dict:
    """What an env of ``make_env`` holds besides its tensordict, as TorchRL state: the
    Kuramoto env's RNG (its ``state_dict``) and the transforms' per-env state (the chain's)."""
    return {"base": env.base_env.state_dict(), "chain": env.state_dict()}


def load_env_state(env, state: dict) -> None:
    env.base_env.load_state_dict(state["base"])
    env.load_state_dict(state["chain"])


def collection_state(collector, envs: dict) -> dict:
    """The envs' state between two collections: their RNGs and transforms' state and, with one
    process, the collector's carrier (the tensordict of the next step: phases, frequencies,
    sample counts of every env). Worker processes (num_collectors > 1) keep their envs to
    themselves: no carrier then."""
    carrier = getattr(collector, "_carrier", None)  # single process only; torchrl has no public getter
    return {
        "carrier": carrier.clone() if carrier is not None else None,
        "envs": {name: env_state(env) for name, env in envs.items() if env is not None},
    }


def restore_collection(collector, envs: dict, state: dict) -> bool:
    """Put the envs back where the interrupted run left them; False without a carrier (the
    resumed run's envs then start new episodes)."""
    for name, saved in state["envs"].items():
        if envs.get(name) is not None:
            load_env_state(envs[name], saved)
    carrier = state["carrier"]
    if carrier is None or getattr(collector, "_carrier", None) is None:
        return False
    collector._carrier = carrier if collector._carrier.device is not None else carrier.clear_device_()
    return True


def save_dqn_state(path: Path, cfg: DictConfig, progress: dict, modules: dict, logger, collector, envs: dict) -> None:
    """Save the training state at a collection boundary (``progress``: counters + best agent;
    ``modules``: everything with a ``state_dict``, replay buffer included)."""
    save_training_state(path, {
        "config": config_sections(cfg, STATE_SECTIONS),
        "progress": progress,
        "modules": {name: module.state_dict() for name, module in modules.items()},
        "logger": logger.state_dict() if logger is not None else None,
        "collection": collection_state(collector if int(cfg.trainer.dqn.num_collectors) == 1 else None, envs),
        "rng": capture_rng(),
    })


def restore_dqn_state(state: dict, modules: dict, logger, collector, envs: dict) -> dict:
    """Load a state of :func:`save_dqn_state` (loaded onto the run's device, config-checked)
    into the freshly built modules and collector; the RNGs last. Returns its ``progress``."""
    for name, module in modules.items():
        module.load_state_dict(state["modules"][name])
    restore_logger(logger, state["logger"])
    if not restore_collection(collector, envs, state["collection"]):
        log.warning("dqn: the worker processes' envs are not restored: the resumed run starts new episodes "
                    "(docs/dqn.md, Resuming training)")
    restore_rng(state["rng"])
    return dict(state["progress"])


def save_due(frames: int, batch_frames: int, dcfg: DictConfig) -> bool:
    """Save after this batch (``batch_frames`` up to ``frames``)? When it reached a multiple of
    ``save_every_frames``, and after the last one (a resumed finished stage trains no more)."""
    every = int(dcfg.save_every_frames)
    return every > 0 and (frames // every > (frames - batch_frames) // every or frames >= dcfg.total_frames)


def check_batches(dcfg: DictConfig, samples_per_decision: int) -> None:
    """``num_collectors`` divides ``num_envs``, and a batch is ``num_envs`` x whole decisions."""
    n, k = int(dcfg.num_collectors), samples_per_decision
    if n < 1 or dcfg.num_envs % n:
        raise PhaseRLError(f"trainer.dqn.num_collectors: {dcfg.num_collectors} must be >= 1 and divide num_envs ({dcfg.num_envs})")
    if dcfg.frames_per_batch % dcfg.num_envs or (dcfg.frames_per_batch // dcfg.num_envs) % k:
        raise PhaseRLError(
            f"trainer.dqn.frames_per_batch: {dcfg.frames_per_batch} must be num_envs ({dcfg.num_envs}) x a multiple "
            f"of the {k} samples of a decision"
        )


@dataclass
class DQNModules:
    """The greedy actor, its ε-greedy exploration, the loss with its target network and updater, the optimiser."""

    actor: torch.nn.Module
    greedy: EGreedyModule
    loss: DQNLoss
    target_updater: SoftUpdate | HardUpdate
    optimizer: torch.optim.Optimizer

    @property
    def policy(self) -> TensorDictSequential:
        return TensorDictSequential(self.actor, self.greedy)

    def update(self, sample: TensorDictBase, max_grad_norm: float) -> torch.Tensor:
        """One gradient step of the DQN loss on ``sample``, then the target network's update."""
        loss = self.loss(sample)["loss"]
        self.optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.loss.parameters(), max_grad_norm)
        self.optimizer.step()
        self.target_updater.step()
        return loss.detach()


def make_dqn_modules(dcfg: DictConfig, env, device: torch.device) -> DQNModules:
    """The modules of ``trainer.dqn`` for ``env``'s actions, all on ``device``."""
    n_actions = len(env.base_env.action_values)
    actor = make_qvalue_actor(n_actions, dcfg.hidden_sizes, spec=Categorical(n_actions, device=device)).to(device)
    greedy = EGreedyModule(
        # unbatched with several workers: their envs hold num_envs / N envs, not num_envs
        env.action_spec if int(dcfg.num_collectors) == 1 else Categorical(n_actions, device=device),
        eps_init=float(dcfg.eps_init),
        eps_end=float(dcfg.eps_end),
        annealing_num_steps=dcfg.annealing_frames,
    ).to(device)
    loss = DQNLoss(actor, loss_function=str(dcfg.loss_function), delay_value=True, double_dqn=dcfg.double_dqn,
                   action_space="categorical")
    loss.make_value_estimator(gamma=dcfg.gamma)
    loss.to(device)
    if dcfg.target_update == "soft":
        target_updater = SoftUpdate(loss, tau=dcfg.tau)
    else:
        target_updater = HardUpdate(loss, value_network_update_interval=dcfg.hard_update_interval)
    return DQNModules(actor, greedy, loss, target_updater, torch.optim.Adam(loss.parameters(), lr=dcfg.lr))


def make_validation_env(cfg: DictConfig, device: torch.device):
    """The envs of the validation rollouts (``eval_trials`` of ``eval_duration_s``, exact phases), or None."""
    dcfg = cfg.trainer.dqn
    if not dcfg.eval_every_frames:
        return None
    # validation episodes last eval_duration_s whatever env.episode_length_s training uses
    val_cfg = OmegaConf.create(OmegaConf.to_container(cfg, resolve=True, enum_to_str=True))
    val_cfg.env.episode_length_s = float(dcfg.eval_duration_s)
    return make_env(val_cfg, batch_size=[dcfg.eval_trials], device=device, seed=dcfg.eval_seed)


def log_batch(logger, counters: dict, greedy: EGreedyModule, losses: list, fps: float) -> None:
    frames = counters["frames"]
    logger.log_scalar("train/r_mean", counters["r_recent"], step=frames)
    logger.log_scalar("train/epsilon", greedy.eps.item(), step=frames)
    logger.log_scalar("train/updates", counters["updates"], step=frames)
    logger.log_scalar("train/fps", fps, step=frames)
    if losses:
        logger.log_scalar("train/loss", torch.stack(losses).mean().item(), step=frames)


def validate_and_keep_best(counters: dict, validation_env, actor, dcfg: DictConfig, logger, name: str) -> None:
    """Validate the greedy actor; keep its weights in ``counters["best"]`` if its ⟨r⟩ is the best yet."""
    counters["next_eval"] += dcfg.eval_every_frames
    r_val = validate(validation_env, actor, dcfg.eval_duration_s, dcfg.eval_seed)
    best = counters["best"]
    if r_val > best["r"]:
        counters["best"] = best = {"r": r_val, "frames": counters["frames"], "state_dict": copy.deepcopy(actor.state_dict())}
    if logger is not None:
        logger.log_scalar("eval/r_mean", r_val, step=counters["frames"])
    log.info("dqn %s: %d frames, validation <r> = %.4f (best %.4f at %d)", name, counters["frames"], r_val,
             best["r"], best["frames"])


def saved_agent(counters: dict) -> dict:
    """What the saved agent is: the frames it was saved at and its validation ⟨r⟩ (None: never validated)."""
    best = counters["best"]
    return {"saved_at_frames": best["frames"] or counters["frames"],
            "validation_r_mean": best["r"] if best["state_dict"] is not None else None}


def save_trained_agent(cfg: DictConfig, run: Run, actor, base, counters: dict) -> Path:
    """The best validated agent (else the last) in ``dqn/agent_<env>.pt`` (and ``trainer.dqn.checkpoint``)."""
    dcfg, best = cfg.trainer.dqn, counters["best"]
    if best["state_dict"] is not None:
        actor.load_state_dict(best["state_dict"])  # the agent with the best validation <r>
    extra = {"frames": counters["frames"], "seed": int(cfg.seed), **saved_agent(counters)}
    checkpoint = dict(
        actions=base.action_values,
        hidden_sizes=dcfg.hidden_sizes,
        env_name=base.name,
        env_config=OmegaConf.to_container(cfg.env, resolve=True, enum_to_str=True),
        trainer_config=OmegaConf.to_container(dcfg, resolve=True, enum_to_str=True),
        extra=extra,
    )
    path = save_agent(run.path("dqn", f"agent_{base.name}.pt"), actor, **checkpoint)
    if dcfg.checkpoint:
        log.info("checkpoint copied to %s", save_agent(dcfg.checkpoint, actor, **checkpoint))
    run.artifacts.setdefault("dqn_checkpoints", {})[base.name] = path
    return path


def record_training(run: Run, cfg: DictConfig, base, counters: dict, seconds: float, path: Path) -> None:
    r_recent = counters["r_recent"]
    run.record({"dqn": {base.name: {
        "frames": counters["frames"],
        "decisions": counters["frames"] // base.samples_per_decision,
        "updates": counters["updates"],
        "num_collectors": int(cfg.trainer.dqn.num_collectors),
        "train_seconds": round(seconds, 2),
        "final_train_r_mean": r_recent if math.isfinite(r_recent) else None,
        **saved_agent(counters),
        "checkpoint": str(path),
    }}})
    log.info("dqn %s: %d frames in %.1f s, checkpoint %s", base.name, counters["frames"], seconds, path)


def train_dqn(cfg: DictConfig, run: Run) -> Path:
    """Train a DQN agent on ``cfg.env``; writes ``dqn/agent.pt`` (and ``trainer.dqn.checkpoint``).

    TorchRL's DQN loop: collect → keep the decision transitions → extend the replay buffer →
    n updates (each with its target update) → log → validate → update the collector's policy.
    """
    dcfg = cfg.trainer.dqn
    device = resolve_device(cfg.device)
    torch.manual_seed(cfg.seed)
    # the training env sees the phases with trainer.dqn.phase_noise; validation the exact ones
    env = make_env(cfg, batch_size=[dcfg.num_envs], device=device, seed=cfg.seed, phase_noise=float(dcfg.phase_noise))
    base, k = env.base_env, env.base_env.samples_per_decision
    check_batches(dcfg, k)
    updates_per_batch = max(1, round(dcfg.replay_ratio * (dcfg.frames_per_batch // k) / dcfg.batch_size))
    dqn = make_dqn_modules(dcfg, env, device)

    state_path = training_state_path(cfg, run.dir, "dqn")
    resumed = load_training_state(state_path, device) if cfg.resume and state_path.is_file() else None
    if resumed is not None:
        check_config(state_path, resumed["config"], cfg)
    done_frames = resumed["progress"]["frames"] if resumed is not None else 0
    collector = make_collector(cfg, env, dqn.policy, device, done_frames=done_frames)
    replay_buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(dcfg.buffer_size, device=device),
                                           sampler=RandomSampler(), batch_size=dcfg.batch_size)
    logger = _logger(dcfg.logger, run)
    validation_env = make_validation_env(cfg, device)
    # everything a training state holds (save_dqn_state / restore_dqn_state)
    modules = {"loss": dqn.loss, "optimizer": dqn.optimizer, "target_updater": dqn.target_updater,
               "exploration": dqn.greedy, "replay_buffer": replay_buffer}
    envs = {"train": env, "validation": validation_env}
    counters = {"frames": 0, "updates": 0, "batches": 0, "next_eval": dcfg.eval_every_frames, "r_recent": float("nan"),
                "best": {"r": -math.inf, "frames": 0, "state_dict": None}}
    if resumed is not None:
        counters = restore_dqn_state(resumed, modules, logger, collector, envs)
        log.info("dqn %s: resumed from %s at %d frames", base.name, state_path, counters["frames"])

    start = time.perf_counter()
    progress = tqdm.tqdm(total=dcfg.total_frames, initial=counters["frames"], disable=not cfg.progress,
                         desc=f"dqn {base.name}", unit="frame")
    for i, data in enumerate(collector, start=counters["batches"]):  # (a resumed finished run: none left)
        if data.batch_dims != 2:  # [workers, envs per worker, T] if a backend stacks the workers
            data = data.reshape(-1, data.shape[-1])
        counters["frames"] += data.numel()
        progress.update(data.numel())
        transitions = decision_transitions(data, k)
        replay_buffer.extend(transitions.reshape(-1))
        dqn.greedy.step(data.numel())

        losses = []
        if counters["frames"] >= dcfg.init_random_frames:
            losses = [dqn.update(replay_buffer.sample(), dcfg.max_grad_norm) for _ in range(updates_per_batch)]
            counters["updates"] += len(losses)
        counters["r_recent"] = transitions["next", "reward"].mean().item()
        if logger is not None and i % dcfg.log_every == 0:
            log_batch(logger, counters, dqn.greedy, losses, (counters["frames"] - done_frames) / (time.perf_counter() - start))
        if validation_env is not None and (counters["frames"] >= counters["next_eval"] or counters["frames"] >= dcfg.total_frames):
            validate_and_keep_best(counters, validation_env, dqn.actor, dcfg, logger, base.name)
        progress.set_postfix(r=f"{counters['r_recent']:.3f}", eps=f"{dqn.greedy.eps.item():.2f}")
        collector.update_policy_weights_()
        if save_due(counters["frames"], data.numel(), dcfg):
            counters["batches"] = i + 1
            save_dqn_state(state_path, cfg, dict(counters), modules, logger, collector, envs)
    progress.close()
    collector.shutdown()
    seconds = time.perf_counter() - start
    path = save_trained_agent(cfg, run, dqn.actor, base, counters)
    record_training(run, cfg, base, counters, seconds, path)
    return path
