"""Config schemas of the trainer group: supervised (estimator) and DQN (agent)."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

from phase_rl.data.config import DataConfig, OutOfFamilyConfig, SyntheticConfig
from phase_rl.errors import PhaseRLError


class Logger(StrEnum):
    """A TorchRL logger (torchrl.record.loggers.get_logger)."""

    csv = "csv"
    tensorboard = "tensorboard"


class EstimatorBaseline(StrEnum):
    """The classical online estimators (phase_rl.signal.baselines.BASELINES)."""

    phase_portrait = "phase_portrait"
    echt = "echt"
    afo = "afo"


class ControlBaseline(StrEnum):
    """The baseline agents (phase_rl.evaluation.controllers)."""

    no_agent = "no_agent"
    fixed = "fixed"
    kuramoto = "kuramoto"
    phase_locking = "phase_locking"


class PhaseLoss(StrEnum):
    """The estimator's loss on (sin, cos): ``mse`` (the paper's) or ``chord`` (their distance: L1 on the circle)."""

    mse = "mse"
    chord = "chord"


class LrSchedule(StrEnum):
    constant = "constant"  # the paper's
    cosine = "cosine"  # annealed to 0 over the run


class TrainingCalibration(StrEnum):
    """How training trajectories are calibrated: on the whole trajectory, or also on random first-l buffers."""

    trajectory = "trajectory"
    mixed = "mixed"


class DQNLossFunction(StrEnum):
    l2 = "l2"
    l1 = "l1"
    smooth_l1 = "smooth_l1"


class TargetUpdate(StrEnum):
    soft = "soft"
    hard = "hard"


@dataclass
class SupervisedConfig:
    """Supervised training of the estimator: a loss on (sin, cos), Adam (paper: MSE, 10 epochs, batch 32)."""

    epochs: int = 10
    loss: PhaseLoss = PhaseLoss.mse
    batch_size: int = 32
    lr: float = 1e-3
    lr_schedule: LrSchedule = LrSchedule.constant
    weight_decay: float = 0.0
    windows_per_epoch: int | None = None  # None: every window of the training set once
    sequence_length: int = 100  # streaming mode: samples per training sequence (zero initial state)
    validation_windows: int = 8192
    calibration: TrainingCalibration = TrainingCalibration.trajectory
    buffer_samples: list[int] = field(default_factory=lambda: [10, 20, 50, 100, 200, 300])
    logger: Logger = Logger.csv
    log_every: int = 200
    save_every: int = 500  # optimiser steps between training states (also one at each epoch end); 0: never
    checkpoint: str | None = None  # where to also copy the best checkpoint (e.g. the shipped one)
    # fine-tuning: start from this estimator checkpoint ("shipped": the package's) instead of
    # random weights, keeping its normaliser; its model config must be the run's
    init_checkpoint: str | None = None
    # more datasets whose train and val splits join those of ``data`` (each split by its own
    # ``split``), e.g. ``defaults: [/data@trainer.supervised.extra_data.wide: synthetic_wide]``
    extra_data: dict[str, DataConfig] = field(default_factory=dict)


@dataclass
class EvaluationConfig:
    """Online evaluation of an estimator, as the paper does it, plus baselines."""

    checkpoint: str | None = None  # None: the run's own (after training) or the shipped one
    buffer_samples: list[int] = field(default_factory=lambda: [10, 20, 50, 100, 200, 300])
    score_from_s: float = 3.0  # every estimator and every l is scored from the same sample
    score_edge_s: float = 1.0  # and not in the last second (Hilbert edge effects of the labels)
    baselines: list[EstimatorBaseline] = field(default_factory=lambda: list(EstimatorBaseline))


@dataclass
class DQNConfig:
    """DQN on the Kuramoto env (TorchRL Collector + replay buffer + DQNLoss).

    Frames are env samples (dt each); a decision (transition) is control_period / dt samples.
    ``frames_per_batch / num_envs`` must be a whole number of control periods.
    """

    total_frames: int = 2_880_000
    frames_per_batch: int = 3200  # 32 envs x 100 samples (1 s) per collection
    num_envs: int = 32
    # 1: the single-process Collector over one batched env of num_envs; N > 1: N worker
    # processes (Collector(num_collectors=N, sync=True)), each a batched env of num_envs / N
    num_collectors: int = 1
    collector_threads: int | None = None  # N > 1: torch threads of the main process (None: cores - N); workers: 1
    buffer_size: int = 100_000  # decision transitions
    batch_size: int = 128
    replay_ratio: float = 8.0  # sampled transitions per new decision transition
    lr: float = 1e-3
    max_grad_norm: float = 10.0
    gamma: float = 0.9  # per decision (control_period)
    loss_function: DQNLossFunction = DQNLossFunction.l2  # DQNLoss's
    double_dqn: bool = True
    target_update: TargetUpdate = TargetUpdate.soft
    tau: float = 0.005
    hard_update_interval: int = 1000  # gradient steps
    eps_init: float = 1.0
    eps_end: float = 0.05
    annealing_frames: int = 1_000_000
    hidden_sizes: list[int] = field(default_factory=lambda: [128, 64])
    init_random_frames: int = 32_000
    logger: Logger | None = Logger.csv  # null: none
    log_every: int = 10  # collections
    # validation: greedy rollouts on seeds other than trainer.dqn_eval.seed; the best agent is kept
    eval_every_frames: int = 288_000  # 0: no validation, the last agent is saved
    eval_trials: int = 8
    eval_duration_s: float = 30.0
    eval_seed: int = 54321
    # frames between training states (at the first collection boundary past each multiple,
    # and after the last collection); 0: never
    save_every_frames: int = 288_000
    checkpoint: str | None = None  # where to also copy the saved checkpoint (e.g. the shipped one)
    # std (rad) of Gaussian noise on the phases the agent sees while it trains (PhaseNoise;
    # validation and evaluation see the exact ones): robustness to an estimator's errors
    phase_noise: float = 0.0

    def __post_init__(self) -> None:
        if self.phase_noise < 0:
            raise PhaseRLError(f"trainer.dqn.phase_noise: must be >= 0 rad, got {self.phase_noise!r}")


@dataclass
class DQNEvalConfig:
    """Evaluation of agents: trials x duration on fixed seeds, against baselines."""

    checkpoints: dict[str, str] = field(default_factory=dict)  # group -> path; empty: the shipped ones
    groups: list[str] = field(default_factory=lambda: ["group1", "group2"])
    trials: int = 5
    duration_s: float = 30.0
    seed: int = 1000
    baselines: list[ControlBaseline] = field(default_factory=lambda: list(ControlBaseline))
    phase_locking_gain: float = 2.0  # K, rad/s per rad of arg q
    phase_locking_tau_s: float = 0.5  # time constant of the mean-field frequency estimate
    figure: bool = True


@dataclass
class GapEvalConfig:
    """Planted marker gaps in the test trajectories (stage ``gap_eval``, phase_rl/evaluation/gaps.py)."""

    gap_s: list[float] = field(default_factory=lambda: [0.05, 0.1, 0.2, 0.5, 1.0, 2.0])
    calibration_samples: int = 200  # the buffer of ``estimate``'s default
    seed: int = 0


class AgentPolicy(StrEnum):
    """The policies of the virtual agent (phase_rl.evaluation.agent_loop.POLICIES)."""

    dqn = "dqn"
    fixed = "fixed"
    kuramoto = "kuramoto"
    phase_locking = "phase_locking"


@dataclass
class AgentReplayConfig:
    """Each policy joins recorded groups from their start (stage ``agent_replay``, docs/agent.md)."""

    source: str | None = None  # null: the synthetic protocol's coupled groups (data.synthetic); else a folder, one group per file
    groups: list[int] = field(default_factory=lambda: [4, 5, 6])  # synthetic groups (1-based; 4-6: the estimator's test groups)
    duration_s: float | None = None  # each recording cut to its first duration_s; null: whole
    policies: list[AgentPolicy] = field(default_factory=lambda: list(AgentPolicy))
    agent: str = "group1"  # the shipped DQN agent (its env sets dt, decisions, actions, bounds)
    checkpoint: str | None = None  # a DQN checkpoint instead of the shipped agent
    calibration_samples: int = 200
    default_frequency: float | None = None  # rad/s; null: each group's mean frequency (the env's agents start at theirs)
    lost_after_s: float = 1.0
    min_participants: int = 2
    phase_locking_gain: float = 2.0
    phase_locking_tau_s: float = 0.5
    figure: bool = True


class ReportPart(StrEnum):
    """The parts of the report (phase_rl/evaluation/report): each writes <part>.json and <part>.md."""

    tuning = "tuning"
    estimators = "estimators"
    closed_loop = "closed_loop"
    control = "control"
    regimes = "regimes"
    agent_replay = "agent_replay"


def estimator_grids() -> dict[str, dict[str, list[Any]]]:
    """The baselines' search spaces (docs/protocol.md, section 4): 36 points each."""
    return {
        "phase_portrait": {"amplitude_window_s": [4.0, 8.0, 12.0], "smoothing_hz": [None, 0.5, 0.8, 1.2, 2.0, 3.0],
                           "cycles": [1.0, 2.0]},
        "echt": {"window_s": [1.0, 2.0, 3.0, 4.0], "bandwidth": [4.0, 8.0, 16.0], "cycles": [0.5, 1.0, 2.0]},
        "afo": {"coupling": [5.0, 10.0, 20.0, 40.0], "frequency_gain": [2.5, 5.0, 10.0],
                "amplitude_window_s": [10.0, 20.0, 30.0]},
    }


@dataclass
class EstimatorReportConfig:
    """Sets, tuning and scoring of the estimators (docs/protocol.md, sections 2-4)."""

    test_data: SyntheticConfig = field(default_factory=lambda: SyntheticConfig(seed=20261221))
    ood: OutOfFamilyConfig = field(default_factory=OutOfFamilyConfig)
    grids: dict[str, dict[str, list[Any]]] = field(default_factory=estimator_grids)
    buffer_samples: list[int] = field(default_factory=lambda: [3, 10, 20, 100, 200, 1000, 2000])
    buffer_score_from_s: float = 23.0  # every l scored from the same sample: 20 s of the largest buffer + 3 s
    resamples: int = 10_000  # bootstrap resamples of participants
    max_trajectories: int | None = None  # per set (None: all); small settings for tests


@dataclass
class LoopReportConfig:
    """The closed loop of docs/protocol.md, section 5."""

    seeds: list[int] = field(default_factory=lambda: [6000, 7000, 8000])
    trials: int = 50  # per seed
    duration_s: float = 30.0
    motions: list[str] = field(default_factory=lambda: ["ellipse", "strokes"])
    noise_mm: list[float] = field(default_factory=lambda: [0.1, 1.0])
    arms: list[str] = field(default_factory=lambda: ["estimated_phase", "phase_portrait"])  # beside true_phase
    spread_agents: dict[str, list[str]] = field(default_factory=dict)  # group -> more agents (packaged names or paths)
    paper_seed: int = 1000
    paper_trials: int = 5


@dataclass
class ControlReportConfig:
    """The control baselines' tuning and test (docs/protocol.md, section 6)."""

    gains: list[float] = field(default_factory=lambda: [0.5, 1.0, 2.0, 4.0, 8.0])
    taus_s: list[float] = field(default_factory=lambda: [0.25, 0.5, 1.0])
    validation_seeds: list[int] = field(default_factory=lambda: [4000, 5000])
    validation_trials: int = 50


@dataclass
class RegimeReportConfig:
    """The Kuramoto regime table (docs/protocol.md, section 7): name -> adjacency, the divisor
    of K in the per-edge coupling, and the agent trained in it per group."""

    regimes: dict[str, dict[str, Any]] = field(default_factory=dict)
    seeds: list[int] = field(default_factory=lambda: [4000, 5000])
    trials: int = 50


@dataclass
class ReportConfig:
    """``+experiment=report``: the protocol's measurements, part by part."""

    parts: list[ReportPart] = field(default_factory=lambda: list(ReportPart))
    dir: str | None = None  # where the parts write and read each other's results (None: the run's folder)
    groups: list[str] = field(default_factory=lambda: ["group1", "group2"])
    estimators: EstimatorReportConfig = field(default_factory=EstimatorReportConfig)
    closed_loop: LoopReportConfig = field(default_factory=LoopReportConfig)
    control: ControlReportConfig = field(default_factory=ControlReportConfig)
    regimes: RegimeReportConfig = field(default_factory=RegimeReportConfig)
    replay_groups: list[int] = field(default_factory=lambda: [1, 2, 3])  # agent_replay: groups of the fresh test protocol


@dataclass
class TrainerConfig:
    supervised: SupervisedConfig = field(default_factory=SupervisedConfig)
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)
    dqn: DQNConfig = field(default_factory=DQNConfig)
    dqn_eval: DQNEvalConfig = field(default_factory=DQNEvalConfig)
    report: ReportConfig = field(default_factory=ReportConfig)
    gaps: GapEvalConfig = field(default_factory=GapEvalConfig)
    agent_replay: AgentReplayConfig = field(default_factory=AgentReplayConfig)
