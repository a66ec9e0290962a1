"""Config schemas of the data group (registered in Hydra's ConfigStore by phase_rl.config)."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class SyntheticConfig:
    """The generated protocol dataset that stands in for the paper's (non-public) recordings.

    Defaults match the paper's protocol: 6 groups x 4 participants x 2 conditions x 6
    trials at 100 Hz. See phase_rl/data/synthetic.py for what each parameter shapes.
    """

    seed: int = 2024
    groups: int = 6
    participants: int = 4
    conditions: list[str] = field(default_factory=lambda: ["blinded", "coupled"])
    trials: int = 6
    rate: float = 100.0
    duration_s: list[float] = field(default_factory=lambda: [30.0, 60.0])
    frequency_hz: list[float] = field(default_factory=lambda: [0.2, 1.5])
    frequency_drift: float = 0.10
    period_jitter: list[float] = field(default_factory=lambda: [0.03, 0.08])
    amplitude_m: list[float] = field(default_factory=lambda: [0.05, 0.30])
    amplitude_jitter: float = 0.15
    principal_share: list[float] = field(default_factory=lambda: [0.90, 0.99])
    harmonics: float = 0.20
    stroke_asymmetry: float = 0.15
    dwell: float = 0.15
    noise_m: list[float] = field(default_factory=lambda: [0.0005, 0.002])
    centre_drift_m: list[float] = field(default_factory=lambda: [0.01, 0.03])
    offset_m: list[float] = field(default_factory=lambda: [0.5, 2.0])
    coupling: float = 1.5
    tempo_consensus: float = 0.9  # coupled trials: weight of the group tempo in each participant's frequency
    gap_trial_fraction: float = 0.3
    gap_s: list[float] = field(default_factory=lambda: [0.05, 0.5])
    sinusoidal_groups: list[int] = field(default_factory=list)  # groups (1-based) of near-sinusoidal, regular movers
    # Wide-motion nuisances, each drawn per trajectory with its probability (0: off, the default;
    # data=synthetic_wide turns them on). Seconds, factors; phase_rl/data/synthetic.py, "Wide motions".
    turn_dwell_probability: float = 0.0  # the hand holds still at every turning point ...
    turn_dwell_s: list[float] = field(default_factory=lambda: [0.1, 1.0])  # ... for this long (per trajectory)
    stop_probability: float = 0.0  # the movement stops once, at a random point of a stroke ...
    stop_s: list[float] = field(default_factory=lambda: [2.0, 5.0])  # ... for this long, then resumes
    speed_change_probability: float = 0.0  # the tempo changes by a factor in speed_change (log-uniform) ...
    speed_change: list[float] = field(default_factory=lambda: [0.6, 1.6])  # ... over a smooth ramp of 2-4 cycles
    diagonal_probability: float = 0.0  # the movement axis at 45 deg between two lab axes, or along a body diagonal


@dataclass
class OutOfFamilyConfig:
    """Out-of-family test motion (phase_rl/data/out_of_family.py): minimum-jerk strokes."""

    seed: int = 20261222
    participants: int = 24
    trials: int = 4
    duration_s: float = 40.0
    rate: float = 100.0
    frequency_hz: list[float] = field(default_factory=lambda: [0.3, 1.2])
    amplitude_m: list[float] = field(default_factory=lambda: [0.025, 0.225])  # half peak-to-peak
    stroke_ratio: list[float] = field(default_factory=lambda: [0.7, 1.4])  # outward / return duration
    dwell_s: list[float] = field(default_factory=lambda: [0.0, 0.6])
    hesitation_probability: float = 0.15
    hesitation_s: list[float] = field(default_factory=lambda: [0.1, 0.3])
    amplitude_drift: float = 0.3
    wobble_deg: float = 10.0
    noise_m: list[float] = field(default_factory=lambda: [0.001, 0.002])


@dataclass
class SplitConfig:
    """Groups 1-3: 70 % train / 30 % val by trajectory; groups 4-6: test (never seen)."""

    train_groups: list[int] = field(default_factory=lambda: [1, 2, 3])
    test_groups: list[int] = field(default_factory=lambda: [4, 5, 6])
    val_fraction: float = 0.3
    seed: int = 0


@dataclass
class DataConfig:
    """Where trajectories come from: the synthetic protocol, or a folder/file of recordings."""

    source: str = "synthetic"  # "synthetic" or a path to a recording or a folder of them
    marker: str | None = None  # marker / rigid body to read from recordings
    unit: str | None = None  # override the unit of plain CSV recordings (default mm)
    cache_dir: str = "${oc.env:PHASE_RL_CACHE,${oc.env:HOME}/.cache/phase_rl}"
    synthetic: SyntheticConfig = field(default_factory=SyntheticConfig)
    split: SplitConfig = field(default_factory=SplitConfig)
