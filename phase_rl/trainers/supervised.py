"""Supervised training of the LSTM phase estimator (stage ``estimator``).

MSE (the paper; or the chord, ``trainer.supervised.loss``) between the network's (sin, cos)
and those of the offline PCA + Hilbert label, Adam, the best epoch on the validation loss
kept. Features come from the one feature step (:func:`phase_rl.serving.step.trajectory_features`)
and are normalised by the checkpoint's own normaliser, fitted on train + val only.
"""

from __future__ import annotations

import logging
import random
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import NamedTuple

import torch
from omegaconf import DictConfig
from torchrl.record.loggers import get_logger
from tqdm import tqdm

from phase_rl.data.dataset import (
    check_dataset,
    errors_named,
    load_dataset,
    split_dataset,
)
from phase_rl.data.windows import LabelledBatch, gather_windows, window_indices
from phase_rl.errors import CheckpointError, PhaseRLError
from phase_rl.modules.lstm import (
    SHIPPED_CHECKPOINT,
    TrainedEstimator,
    estimator_config_from,
)
from phase_rl.run import Run
from phase_rl.serving.step import calibrate, trajectory_features
from phase_rl.signal.features import (
    FeatureConfig,
    Normaliser,
    buffer_statistics,
    running_start,
)
from phase_rl.trainers.checkpointing import (
    capture_rng,
    check_config,
    config_sections,
    first_difference,
    load_training_state,
    restore_logger,
    restore_rng,
    save_training_state,
    shown,
    training_state_path,
)

log = logging.getLogger("phase_rl")


def buffer_copy(batch: LabelledBatch, lengths: list[int]) -> CalibratedCopy:
    """A copy of every trajectory as an online user's stream sees it: calibrated on its first
    ``lengths[i]`` samples, nothing seen before the buffer is full."""
    calibrated = torch.full_like(batch.positions, float("nan"))
    rotations, statistics = [], []
    for i, samples in enumerate(lengths):
        piece, rotation = calibrate(batch.positions[i : i + 1], samples)
        statistics.append(buffer_statistics(piece[0, :samples]))
        piece[:, : samples - 1] = float("nan")
        calibrated[i : i + 1] = piece
        rotations.append(rotation)
    return CalibratedCopy(calibrated, torch.cat(rotations), torch.tensor(lengths), torch.stack(statistics))


class CalibratedCopy(NamedTuple):
    """A calibrated copy of a training set's trajectories."""

    positions: torch.Tensor  # [N, T, 3] calibrated (NaN: withheld)
    rotations: torch.Tensor  # [N, 3, 3]
    lengths: torch.Tensor | None  # [N] the buffers' l; None: whole-trajectory calibration
    statistics: torch.Tensor | None  # [N, 4] the buffers' (phase_rl.signal.features.buffer_statistics)

    def features(self, rate: float, config: FeatureConfig) -> tuple[torch.Tensor, torch.Tensor]:
        """Raw features ``[N, T, 6]`` and validity ``[N, T]``, as the online step computes them."""
        start = None if self.statistics is None else running_start(self.statistics, self.lengths, rate, config)
        return trajectory_features(self.positions, rate, config, self.rotations, self.lengths, start)


def calibrated_copies(batch: LabelledBatch, mode: str, buffer_samples: list[int], seed: int) -> list[CalibratedCopy]:
    """The calibrated copies for training: whole-trajectory calibration, plus, in ``mixed`` mode,
    a copy calibrated from a buffer of the first l samples (l drawn per trajectory; the samples
    before the buffer is full are withheld, as online)."""
    copies = [CalibratedCopy(*calibrate(batch.positions, None), None, None)]
    if mode == "mixed":
        rng = random.Random(seed)
        lengths = [rng.choice(buffer_samples) for _ in range(batch.positions.shape[0])]
        copies.append(buffer_copy(batch, lengths))
    elif mode != "trajectory":
        raise ValueError(f"trainer.supervised.calibration must be 'trajectory' or 'mixed', got {mode!r}")
    return copies


class WindowSet:
    """The trainable windows of a set: features ``[N, T, 6]`` and the (trajectory, end sample)
    ``index`` of every window of ``length`` consecutive valid, labelled features."""

    def __init__(self, features: torch.Tensor, valid: torch.Tensor, labels: torch.Tensor, length: int):
        self.features, self.labels, self.length = features, labels, length
        self.index = window_indices(valid, labels, length)

    def __len__(self) -> int:
        return len(self.index)

    def draw(self, count: int, generator: torch.Generator) -> torch.Tensor:
        """``count`` rows for an epoch: uniform windows without replacement."""
        return torch.randperm(len(self.index), generator=generator)[:count]

    def batch(self, rows: torch.Tensor, estimator: TrainedEstimator) -> "TrainingBatch":
        index = self.index[rows]
        windows = estimator.normalise(gather_windows(self.features, index, self.length))
        if estimator.config.streaming:
            labels = self.labels[index[:, :1], index[:, 1:] + torch.arange(-self.length + 1, 1)]
        else:
            labels = self.labels[index[:, 0], index[:, 1]]
        target = torch.stack([torch.sin(labels), torch.cos(labels)], -1).float()
        return TrainingBatch(windows, target)


@dataclass
class TrainingBatch:
    """Sequences ``[N, L, 6]`` (normalised) and their targets ``[N, L, 2]`` (or ``[N, 2]`` for windows)."""

    windows: torch.Tensor
    target: torch.Tensor


# the chord loss's smoothing (in units of the unit circle): its gradient is defined at zero error
CHORD_EPS = 1e-3


def phase_loss(output: torch.Tensor, target: torch.Tensor, kind: str) -> torch.Tensor:
    """The loss between the network's (sin, cos) and the label's, over the last dimension.

    ``mse`` (the paper): their mean squared difference, whose minimiser is the mean of the
    label's (sin, cos). ``chord``: the mean distance between them, |Δθ| for small errors and
    2 at π; an L1 loss on the circle, whose minimiser is a circular median, the estimate
    that minimises the mean absolute circular error the evaluation scores.
    """
    return _pointwise_loss(output, target, kind).mean()


def _pointwise_loss(output: torch.Tensor, target: torch.Tensor, kind: str) -> torch.Tensor:
    """:func:`phase_loss` before its mean: per sample ``[...]`` (chord) or per component ``[..., 2]`` (mse)."""
    if kind == "chord":
        return torch.sqrt((output - target).square().sum(-1) + CHORD_EPS**2)
    return (output - target).square()


def orientation_free_loss(output: torch.Tensor, target: torch.Tensor, kind: str) -> torch.Tensor:
    """:func:`phase_loss` of each sequence (or window) against its labels or its labels + pi
    (target -> -target), whichever is lower, averaged: after a short calibration buffer the
    features may be oriented the other way than the labels' convention, and the estimator keeps
    the orientation it starts with (docs/decisions/044-orientation-fixed-once.md), as it is scored."""
    straight = _pointwise_loss(output, target, kind).flatten(1).mean(1)
    turned = _pointwise_loss(output, -target, kind).flatten(1).mean(1)
    return torch.minimum(straight, turned).mean()


def window_loss(estimator: TrainedEstimator, batch: TrainingBatch, kind: str) -> torch.Tensor:
    """The orientation-free phase loss; in streaming mode over a sequence, on the outputs an
    online stream emits (from the ``w``-th sample of its run of valid features on)."""
    if not estimator.config.streaming:
        return orientation_free_loss(estimator.network.window_output(batch.windows)[:, None], batch.target[:, None], kind)
    warmup = estimator.config.window
    output, _ = estimator.network(batch.windows)
    return orientation_free_loss(output[:, warmup:], batch.target[:, warmup:], kind)


def training_splits(cfg: DictConfig) -> dict[str, list]:
    """The train and val trajectories of ``data`` and of every ``trainer.supervised.extra_data``
    entry, each dataset split by its own ``split``, the lists joined in that order."""
    datasets = {"data": cfg.data, **{f"trainer.supervised.extra_data.{name}": data
                                     for name, data in cfg.trainer.supervised.extra_data.items()}}
    for key, data in datasets.items():  # every config checked before any dataset is made
        with errors_named(key):
            check_dataset(data)
    splits = []
    for key, data in datasets.items():
        with errors_named(key):
            splits.append(split_dataset(load_dataset(data), data.split))
    return {name: [t for split in splits for t in split[name]] for name in ("train", "val")}


def build_window_sets(cfg: DictConfig) -> tuple[dict[str, WindowSet], Normaliser, float]:
    """Label, calibrate and featurise train and val; fit the normaliser on them only."""
    model_cfg = estimator_config_from(cfg.model)
    train_cfg = cfg.trainer.supervised
    splits = training_splits(cfg)
    length = train_cfg.sequence_length if model_cfg.streaming else model_cfg.window
    raw: dict[str, tuple] = {}
    for name in ("train", "val"):
        batch = LabelledBatch.from_trajectories(splits[name])
        copies = calibrated_copies(batch, train_cfg.calibration, list(train_cfg.buffer_samples), cfg.seed)
        pairs = [copy.features(batch.rate, model_cfg.features) for copy in copies]
        features = torch.cat([f for f, _ in pairs])
        valid = torch.cat([v for _, v in pairs])
        raw[name] = (features, valid, batch.labels.repeat(len(copies), 1), batch.rate)
    normaliser = Normaliser.fit(torch.cat([raw[name][0].flatten(0, 1) for name in ("train", "val")]))
    sets = {name: WindowSet(f, v, labels, length) for name, (f, v, labels, _) in raw.items()}
    return sets, normaliser, raw["train"][3]


def network_of(config) -> dict:
    """What a fine-tuned network must share with its parent: its config but the features, which
    may change (learning to read new features is what the fine-tuning is for)."""
    return {key: value for key, value in asdict(config).items() if key != "features"}


def fine_tuning_parent(cfg: DictConfig) -> TrainedEstimator | None:
    """The checkpoint of ``trainer.supervised.init_checkpoint`` ("shipped": the package's) that
    training starts from, checked against the run's model before any data is prepared; None
    trains from fresh weights. A fine-tuned network keeps its parent's normaliser: it must see
    its inputs scaled as it learned them. Its features are the run's (``model.features``)."""
    source = cfg.trainer.supervised.init_checkpoint
    if source is None:
        return None
    path = SHIPPED_CHECKPOINT if source == "shipped" else Path(source)
    try:
        parent = TrainedEstimator.load(path)
    except CheckpointError as error:
        raise PhaseRLError(f"trainer.supervised.init_checkpoint: {error}") from None
    config = estimator_config_from(cfg.model)
    found = first_difference(network_of(parent.config), network_of(config), "model")
    if found is not None:
        key, was, now = found
        raise PhaseRLError(f"trainer.supervised.init_checkpoint: {path} was trained with {key}={shown(was)}, "
                           f"this run has {key}={shown(now)}")
    parent.config = config  # the run's features from now on
    return parent.train()


def validation_loss(estimator: TrainedEstimator, windows: WindowSet, rows: torch.Tensor, kind: str) -> float:
    """The mean loss over the validation rows, in eval mode (no dropout)."""
    estimator.eval()
    with torch.no_grad():
        total = sum(window_loss(estimator, windows.batch(chunk, estimator), kind).item() * len(chunk)
                    for chunk in rows.split(4096))
    return total / len(rows)


def make_scheduler(optimiser: torch.optim.Optimizer, schedule: str, total_steps: int):
    """The learning-rate schedule: constant (the paper) or cosine-annealed over the run."""
    if schedule == "cosine":
        return torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, T_max=max(1, total_steps))
    if schedule == "constant":
        return torch.optim.lr_scheduler.LambdaLR(optimiser, lambda _: 1.0)
    raise ValueError(f"trainer.supervised.lr_schedule must be 'constant' or 'cosine', got {schedule!r}")


# what a training state of the estimator belongs to (a resumed run must have the same)
STATE_SECTIONS = ["seed", "data", "model", "trainer.supervised"]


@dataclass
class Progress:
    """Where the estimator's training is: all a resumed run needs besides modules and RNGs."""

    epoch: int = 0  # epochs finished
    step: int = 0  # optimiser steps, in all
    step_in_epoch: int = 0  # of the unfinished epoch ``epoch``
    order: torch.Tensor | None = None  # its windows, in the order drawn for it (None: not drawn yet)
    running: float = 0.0  # the sum of its train losses so far
    best: float = float("inf")  # the best validation loss (the one of checkpoints/estimator.pt)
    history: list[dict] = field(default_factory=list)


def save_estimator_state(path: Path, cfg: DictConfig, progress: Progress, estimator, optimiser, scheduler,
                         logger, generator: torch.Generator) -> None:
    """Save the training state after an optimiser step or an epoch end (atomic)."""
    save_training_state(path, {
        "config": config_sections(cfg, STATE_SECTIONS),
        "progress": asdict(progress),
        "network": estimator.network.state_dict(),
        "optimiser": optimiser.state_dict(),
        "scheduler": scheduler.state_dict(),
        "logger": logger.state_dict() if logger is not None else None,
        "rng": capture_rng({"windows": generator}),
    })


def restore_estimator_state(path: Path, cfg: DictConfig, estimator, optimiser, scheduler, logger,
                            generator: torch.Generator) -> Progress:
    """Load a state of :func:`save_estimator_state` into the freshly built modules; the RNGs
    are restored last, so the next step draws what the interrupted run would have drawn."""
    state = load_training_state(path)
    check_config(path, state["config"], cfg)
    estimator.network.load_state_dict(state["network"])
    optimiser.load_state_dict(state["optimiser"])
    scheduler.load_state_dict(state["scheduler"])
    restore_logger(logger, state["logger"])
    restore_rng(state["rng"], {"windows": generator})
    return Progress(**state["progress"])


def train_estimator(cfg: DictConfig, run: Run) -> None:
    """Stage ``estimator``: train, keep the best epoch, save ``checkpoints/estimator.pt``.

    Every ``save_every`` optimiser steps and at each epoch end the training state is saved
    (``checkpoints/training_state.pt``); with ``resume=true`` training continues from it at
    the next step, bit for bit the run that was not interrupted.
    """
    torch.manual_seed(cfg.seed)
    start = time.perf_counter()
    training = prepare_training(cfg, run, start)
    progress, resumed_from = start_or_resume(training)
    for epoch in range(progress.epoch, cfg.trainer.supervised.epochs):
        train_epoch(training, progress, epoch)
        end_epoch(training, progress, epoch)
    record_training(training, progress, run, start, resumed_from)


@dataclass
class EstimatorTraining:
    """What a training run of the estimator works with (:func:`prepare_training`)."""

    cfg: DictConfig
    sets: dict[str, WindowSet]
    estimator: TrainedEstimator
    optimiser: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler
    logger: object  # a torchrl logger
    generator: torch.Generator  # draws the validation rows, then each epoch's order
    val_rows: torch.Tensor
    steps_per_epoch: int
    checkpoint: Path  # the best epoch's estimator checkpoint
    state_path: Path  # the training state
    origin: dict  # what the checkpoint's info says of a fine-tuning parent ({}: none)

    def save(self, progress: Progress) -> None:
        save_estimator_state(self.state_path, self.cfg, progress, self.estimator, self.optimiser, self.scheduler,
                             self.logger, self.generator)

    def validation_loss(self) -> float:
        return validation_loss(self.estimator, self.sets["val"], self.val_rows, self.cfg.trainer.supervised.loss)


def prepare_training(cfg: DictConfig, run: Run, start: float) -> EstimatorTraining:
    """The windows, the estimator (fresh, or the fine-tuning parent), its optimiser, schedule and
    logger, and the seeded generator with the validation rows drawn from it; ``start``: when
    the stage began (for the log)."""
    train_cfg = cfg.trainer.supervised
    parent = fine_tuning_parent(cfg)
    sets, normaliser, rate = build_window_sets(cfg)
    log.info("windows: %d train, %d val (%.1f s to prepare)", len(sets["train"]), len(sets["val"]), time.perf_counter() - start)

    if parent is not None and parent.rate != rate:
        raise PhaseRLError(f"trainer.supervised.init_checkpoint: its network runs at {parent.rate:g} Hz, "
                           f"the data at {rate:g} Hz")
    estimator = parent if parent is not None else TrainedEstimator(estimator_config_from(cfg.model), normaliser, rate)
    origin = {"fine_tuned_from": train_cfg.init_checkpoint, "parent": parent.info} if parent is not None else {}
    optimiser = torch.optim.Adam(estimator.parameters(), lr=train_cfg.lr, weight_decay=train_cfg.weight_decay)
    logger = get_logger(train_cfg.logger, logger_name=str(run.path("logs")), experiment_name="estimator")
    generator = torch.Generator().manual_seed(cfg.seed)
    val_rows = torch.randperm(len(sets["val"]), generator=generator)[: train_cfg.validation_windows]
    per_epoch = min(train_cfg.windows_per_epoch or len(sets["train"]), len(sets["train"]))
    steps_per_epoch = max(1, per_epoch // train_cfg.batch_size)
    scheduler = make_scheduler(optimiser, train_cfg.lr_schedule, steps_per_epoch * train_cfg.epochs)
    return EstimatorTraining(cfg, sets, estimator, optimiser, scheduler, logger, generator, val_rows, steps_per_epoch,
                             run.path("checkpoints", "estimator.pt"), training_state_path(cfg, run.dir, "estimator"),
                             origin)


def start_or_resume(training: EstimatorTraining) -> tuple[Progress, int | None]:
    """Where training starts: from the training state with ``resume=true`` (and the step it was
    saved at), else from the beginning; a fine-tuning run that starts logs its parent's loss."""
    cfg = training.cfg
    progress, resumed_from = Progress(), None
    if cfg.resume and training.state_path.is_file():
        progress = restore_estimator_state(training.state_path, cfg, training.estimator, training.optimiser,
                                           training.scheduler, training.logger, training.generator)
        resumed_from = progress.step
        log.info("resumed from %s: epoch %d, step %d", training.state_path, progress.epoch + 1, progress.step)
    if training.origin and progress.step == 0:  # (a resumed run has moved on from the parent)
        log.info("epoch 0 (%s): val loss %.5f", cfg.trainer.supervised.init_checkpoint, training.validation_loss())
    return progress, resumed_from


def train_epoch(training: EstimatorTraining, progress: Progress, epoch: int) -> None:
    """The optimiser steps of ``epoch`` (from ``progress.step_in_epoch`` on, in the order drawn
    for it), the train loss logged every ``log_every`` steps, a training state saved every
    ``save_every`` within the epoch."""
    cfg, train_cfg, estimator = training.cfg, training.cfg.trainer.supervised, training.estimator
    steps_per_epoch = training.steps_per_epoch
    estimator.train()
    if progress.order is None:
        progress.order = training.sets["train"].draw(steps_per_epoch * train_cfg.batch_size, training.generator)
    batches = progress.order.view(steps_per_epoch, -1)[progress.step_in_epoch :]
    bar = tqdm(batches, desc=f"epoch {epoch + 1}/{train_cfg.epochs}", disable=not cfg.progress,
               initial=progress.step_in_epoch, total=steps_per_epoch)
    for rows in bar:
        loss = window_loss(estimator, training.sets["train"].batch(rows, estimator), train_cfg.loss)
        training.optimiser.zero_grad()
        loss.backward()
        training.optimiser.step()
        training.scheduler.step()
        progress.step += 1
        progress.step_in_epoch += 1
        progress.running += loss.item()
        if progress.step % train_cfg.log_every == 0:
            training.logger.log_scalar("train/loss", loss.item(), step=progress.step)
            bar.set_postfix(loss=f"{loss.item():.4f}")
        mid_epoch = progress.step_in_epoch < steps_per_epoch  # (the epoch end saves anyway)
        if train_cfg.save_every and progress.step % train_cfg.save_every == 0 and mid_epoch:
            training.save(progress)


def end_epoch(training: EstimatorTraining, progress: Progress, epoch: int) -> None:
    """After ``epoch``'s steps: the validation loss, the history, the checkpoint if it is the
    best so far, and then the training state."""
    cfg = training.cfg
    val_loss = training.validation_loss()
    train_loss = progress.running / training.steps_per_epoch
    training.logger.log_scalar("val/loss", val_loss, step=progress.step)
    progress.history.append({"epoch": epoch + 1, "train_loss": train_loss, "val_loss": val_loss})
    log.info("epoch %d: train loss %.5f, val loss %.5f", epoch + 1, train_loss, val_loss)
    if val_loss < progress.best:
        progress.best = val_loss
        training.estimator.save(training.checkpoint, epoch=epoch + 1, val_loss=val_loss, experiment=cfg.name,
                                seed=cfg.seed, **training.origin)
    progress.epoch, progress.step_in_epoch, progress.order, progress.running = epoch + 1, 0, None, 0.0
    if cfg.trainer.supervised.save_every:
        training.save(progress)  # after the best checkpoint: a resumed run never misses it


def record_training(training: EstimatorTraining, progress: Progress, run: Run, start: float,
                    resumed_from: int | None) -> None:
    """Copy the best checkpoint where ``trainer.supervised.checkpoint`` says, plot the learning
    curve and record the training in the run's results (``start``: when the stage began)."""
    checkpoint, copy = training.checkpoint, training.cfg.trainer.supervised.checkpoint
    if copy:
        Path(copy).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(checkpoint, copy)
    plot_learning_curve(progress.history, run.path("figures", "learning_curve.png"))
    run.artifacts["estimator_checkpoint"] = str(checkpoint)
    run.record({
        "estimator_training": {
            "history": progress.history,
            "best_val_loss": progress.best,
            "train_windows": len(training.sets["train"]),
            "seconds": time.perf_counter() - start,
            "checkpoint": str(checkpoint),
            **({"resumed_from_step": resumed_from} if resumed_from is not None else {}),
        }
    })


def plot_learning_curve(history: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    epochs = [h["epoch"] for h in history]
    ax.plot(epochs, [h["train_loss"] for h in history], "o-", label="train")
    ax.plot(epochs, [h["val_loss"] for h in history], "s-", label="validation")
    ax.set(xlabel="epoch", ylabel="MSE on (sin, cos)", yscale="log", title="Estimator training")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
