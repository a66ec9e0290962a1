"""Config schemas of the measuring stages that have their own root key (registered by phase_rl.config)."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

from phase_rl.data.config import OutOfFamilyConfig


class BudgetSet(StrEnum):
    """The sets the condition budget scores: the run's validation and test splits, the out-of-family test set."""

    val = "val"
    ood = "ood"
    test = "test"


@dataclass
class ConditionBudgetConfig:
    """The estimator's error by motion condition (stage ``condition_budget``,
    phase_rl/evaluation/condition_budget.py)."""

    # the estimators: "shipped", "trained" (this run's) or a checkpoint path; the first is the
    # reference of the paired differences; empty: trainer.evaluation.checkpoint, else this
    # run's, else the shipped one
    checkpoints: list[str] = field(default_factory=list)
    sets: list[BudgetSet] = field(default_factory=lambda: [BudgetSet.val, BudgetSet.ood])
    calibration_samples: int | None = 200  # the buffer (estimate's default); null: the whole trajectory
    after_stop_s: float = 2.0  # the samples scored as "after a stop"
    resamples: int = 10_000  # bootstrap resamples of participants
    max_trajectories: int | None = None  # per set (None: all); small settings for tests
    ood: OutOfFamilyConfig = field(default_factory=OutOfFamilyConfig)
    figure: bool = True
