"""Helpers shared by the tests (plain functions; fixtures live in conftest.py)."""

import numpy as np
import torch
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra

from phase_rl.config import CONF_DIR
from phase_rl.modules.config import EstimatorConfig
from phase_rl.modules.lstm import TrainedEstimator
from phase_rl.signal.features import FeatureConfig, Normaliser


def oscillation(seconds=12.0, rate=100.0, frequency=0.8, amplitude=0.12, seed=0, axis=(0.6, 0.3, 0.74)):
    """A noisy, slightly non-sinusoidal 3-D oscillation in metres, along ``axis``, with an offset."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * rate)) / rate
    phase = 2 * np.pi * frequency * t + 0.3 * np.sin(2 * np.pi * 0.05 * t)
    x = amplitude * (np.cos(phase) + 0.1 * np.cos(2 * phase))
    y = 0.2 * amplitude * np.sin(phase)
    axis = np.asarray(axis) / np.linalg.norm(axis)
    other = np.cross(axis, [0.0, 0.0, 1.0])
    other /= np.linalg.norm(other)
    positions = x[:, None] * axis + y[:, None] * other + np.array([0.8, -1.1, 1.3])
    return positions + rng.normal(0, 0.001, positions.shape)


def served_with(**features) -> TrainedEstimator:
    """The shipped estimator served with these ``model.features`` options."""
    estimator = TrainedEstimator.load()
    for name, value in features.items():
        setattr(estimator.config.features, name, value)
    return estimator


def composed(*overrides):
    """The root config composed as the entry point composes it, with ``overrides``."""
    GlobalHydra.instance().clear()
    with initialize_config_dir(CONF_DIR, version_base="1.3"):
        cfg = compose("config", overrides=list(overrides))
    GlobalHydra.instance().clear()
    return cfg


def untrained(streaming=False, scale="adaptive", window=10, seed=0):
    torch.manual_seed(seed)
    config = EstimatorConfig(window=window, hidden_size=16, streaming=streaming, features=FeatureConfig(scale=scale))
    normaliser = Normaliser(low=-torch.full((6,), 2.0), high=torch.full((6,), 2.0))
    return TrainedEstimator(config, normaliser, rate=100.0).eval()
