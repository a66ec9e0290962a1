"""One recorded (or synthesised) 3-D end-effector trajectory."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from phase_rl.errors import RecordingError


@dataclass(frozen=True)
class Trajectory:
    """Positions of one marker over time.

    Attributes:
        positions: ``[T, 3]`` float64, metres. Occluded samples are NaN.
        rate: sampling rate in Hz.
        group, participant, condition, trial: protocol metadata (``None`` when unknown).
        source: the file it was read from (or ``"synthetic"``).
        marker: the marker / rigid-body name it was read from.
    """

    positions: np.ndarray
    rate: float
    group: int | None = None
    participant: int | None = None
    condition: str | None = None
    trial: int | None = None
    source: str = ""
    marker: str = ""
    extra: dict = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        positions = np.asarray(self.positions, dtype=np.float64)
        if positions.ndim != 2 or positions.shape[1] != 3:
            raise RecordingError(f"{self.source or 'trajectory'}: positions must be [T, 3], got {list(positions.shape)}")
        if not np.isfinite(self.rate) or self.rate <= 0:
            raise RecordingError(f"{self.source or 'trajectory'}: sampling rate must be positive, got {self.rate}")
        object.__setattr__(self, "positions", positions)

    @property
    def valid(self) -> np.ndarray:
        """``[T]`` bool: True where the marker was seen (all three coordinates finite)."""
        return np.isfinite(self.positions).all(axis=1)

    @property
    def times(self) -> np.ndarray:
        """``[T]`` seconds from the first sample."""
        return np.arange(len(self.positions)) / self.rate

    @property
    def duration(self) -> float:
        return len(self.positions) / self.rate

    @property
    def name(self) -> str:
        """A short identifier, e.g. ``g1_p2_coupled_t3`` or the file stem and marker."""
        if self.group is not None:
            return f"g{self.group}_p{self.participant}_{self.condition}_t{self.trial}"
        return f"{self.source}:{self.marker}" if self.marker else self.source

    def __len__(self) -> int:
        return len(self.positions)

    def with_positions(self, positions: np.ndarray) -> "Trajectory":
        return replace(self, positions=positions)

    def require_data(self, min_valid: int = 2) -> "Trajectory":
        """Raise a one-line error if fewer than ``min_valid`` samples were seen."""
        n = int(self.valid.sum())
        if n < min_valid:
            what = "is empty" if len(self) == 0 else f"has {n} valid samples of {len(self)} (needs {min_valid})"
            raise RecordingError(f"{self.source or 'trajectory'}{':' + self.marker if self.marker else ''} {what}")
        return self
