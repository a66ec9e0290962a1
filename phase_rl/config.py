"""The root config schema, registered in Hydra's ConfigStore at import time.

Every YAML file under phase_rl/conf/ (``CONF_DIR``, shipped in the wheel) is merged onto these dataclasses, so a misspelt key or a
value of the wrong type fails when the config is composed, with Hydra's message naming
the key, before any work starts.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path

from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf

from phase_rl.conf import CONF_DIR  # (the package's Hydra config directory, re-exported)
from phase_rl.data.config import DataConfig
from phase_rl.envs.config import KuramotoEnvConfig
from phase_rl.evaluation.config import ConditionBudgetConfig
from phase_rl.errors import PhaseRLError
from phase_rl.modules.config import EstimatorConfig
from phase_rl.trainers.config import TrainerConfig
from phase_rl.transforms.config import TransformsConfig


class Stage(StrEnum):
    """The stages a run can list (``phase_rl.train.STAGES`` runs each)."""

    estimator = "estimator"
    estimator_eval = "estimator_eval"
    dqn = "dqn"
    dqn_eval = "dqn_eval"
    closed_loop = "closed_loop"
    gap_eval = "gap_eval"
    error_budget = "error_budget"
    condition_budget = "condition_budget"
    agent_replay = "agent_replay"
    report = "report"


@dataclass
class Config:
    """One run: which stages to run, on which data, with which model, env and trainers."""

    name: str = "default"
    stages: list[Stage] = field(default_factory=lambda: [Stage.estimator_eval, Stage.dqn_eval, Stage.closed_loop])
    seed: int = 0
    device: str = "cpu"
    threads: int = 1  # torch intra-op threads
    progress: bool = True
    resume: bool = False  # continue the training stages from the training states in the run directory
    data: DataConfig = field(default_factory=DataConfig)
    model: EstimatorConfig = field(default_factory=EstimatorConfig)
    env: KuramotoEnvConfig = field(default_factory=KuramotoEnvConfig)
    transforms: TransformsConfig = field(default_factory=TransformsConfig)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)
    condition_budget: ConditionBudgetConfig = field(default_factory=ConditionBudgetConfig)


ConfigStore.instance().store(name="base_config", node=Config)


def group_option(group: str, option: str, key: str) -> DictConfig:
    """The YAML of option ``option`` of config group ``group`` (``phase_rl/conf/<group>/<option>.yaml``),
    for a stage that needs another option of a group than the run's own (another env group);
    a one-line PhaseRLError naming ``key`` if there is no such option."""
    path = Path(CONF_DIR) / group / f"{option}.yaml"
    if not path.is_file():
        known = sorted(p.stem for p in path.parent.glob("*.yaml"))
        raise PhaseRLError(f"{key}: no {group} option {option!r}; known: {', '.join(known)}")
    return OmegaConf.load(path)
