"""The phase estimator network and its checkpoints.

The paper's network: an LSTM over a window of ``w`` feature vectors (position + velocity),
dropout, and a linear layer with two outputs read as (sin theta, cos theta). In streaming
mode the same LSTM carries its state from sample to sample instead of re-reading a window.
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, fields
from pathlib import Path

import torch
from omegaconf import OmegaConf
from tensordict.nn import TensorDictModule
from torch import nn

from phase_rl.errors import CheckpointError, PhaseRLError
from phase_rl.modules.config import EstimatorConfig
from phase_rl.run import atomic_write, load_saved
from phase_rl.signal.features import FEATURE_DIM, FeatureConfig, Normaliser

CHECKPOINT_KIND = "phase_rl.estimator"
CHECKPOINT_VERSION = 1
SHIPPED_CHECKPOINT = Path(__file__).resolve().parent.parent / "checkpoints" / "estimator.pt"


class PhaseLSTM(nn.Module):
    """LSTM -> dropout -> Linear(2): features ``[N, L, 6]`` -> (sin, cos) ``[N, L, 2]``."""

    def __init__(self, hidden_size: int = 128, num_layers: int = 1, dropout: float = 0.2):
        super().__init__()
        self.lstm = nn.LSTM(
            FEATURE_DIM, hidden_size, num_layers, batch_first=True, dropout=dropout if num_layers > 1 else 0.0
        )
        self.dropout = nn.Dropout(dropout)
        self.head = nn.Linear(hidden_size, 2)

    def forward(self, features: torch.Tensor, state: tuple[torch.Tensor, torch.Tensor] | None = None):
        """All outputs ``[N, L, 2]`` of a sequence, and the final LSTM state."""
        output, state = self.lstm(features, state)
        return self.head(self.dropout(output)), state

    def step(self, features: torch.Tensor, state: tuple[torch.Tensor, torch.Tensor]):
        """One sample, for inference: features ``[N, 6]`` and state ``[layers, N, H]`` ->
        (sin, cos) ``[N, 2]`` and the new state. The same arithmetic as :meth:`forward` on a
        sequence of length 1 (in eval mode), through ``lstm_cell``: one fused cell per layer
        instead of a whole sequence kernel, several times faster for one sample."""
        hidden, cell = [], []
        x = features
        for layer in range(self.lstm.num_layers):
            weights = [getattr(self.lstm, f"{name}_l{layer}") for name in ("weight_ih", "weight_hh", "bias_ih", "bias_hh")]
            h, c = torch.lstm_cell(x, (state[0][layer], state[1][layer]), *weights)
            hidden.append(h)
            cell.append(c)
            x = h
        return self.head(x), (torch.stack(hidden), torch.stack(cell))

    def window_output(self, windows: torch.Tensor) -> torch.Tensor:
        """(sin, cos) ``[N, 2]`` at the last sample of each window ``[N, w, 6]``."""
        output, _ = self.lstm(windows)
        return self.head(self.dropout(output[:, -1]))


def sincos_to_phase(sincos: torch.Tensor) -> torch.Tensor:
    """theta = atan2(sin, cos) from the network's two outputs ``[..., 2]``."""
    return torch.atan2(sincos[..., 0], sincos[..., 1])


def as_tensordict_module(network: PhaseLSTM) -> TensorDictModule:
    """The window estimator as a TensorDictModule: ``features_window`` -> ``phase_sincos``."""

    class _WindowHead(nn.Module):
        def __init__(self, net: PhaseLSTM):
            super().__init__()
            self.net = net

        def forward(self, windows: torch.Tensor) -> torch.Tensor:
            return self.net.window_output(windows)

    return TensorDictModule(_WindowHead(network), in_keys=["features_window"], out_keys=["phase_sincos"])


def state_digest(module: nn.Module) -> "hashlib._Hash":
    """The sha256 of ``module``'s state_dict: each name, then its tensor's bytes, in order (to
    update further, or to read with ``hexdigest``)."""
    digest = hashlib.sha256()
    for name, tensor in module.state_dict().items():
        digest.update(name.encode())
        digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return digest


class TrainedEstimator(nn.Module):
    """A trained network with everything needed to use it: config, normaliser, rate."""

    def __init__(self, config: EstimatorConfig, normaliser: Normaliser, rate: float):
        super().__init__()
        self.config = config
        self.normaliser = normaliser
        self.rate = float(rate)
        self.network = PhaseLSTM(config.hidden_size, config.num_layers, config.dropout)

    def normalise(self, features: torch.Tensor) -> torch.Tensor:
        """Network input from raw features (invalid entries are zeroed, then min-max scaled)."""
        return self.normaliser(features.masked_fill(torch.isnan(features), 0.0))

    def weights_digest(self) -> str:
        """The first 16 hex digits of :func:`state_digest` of the network: what docs/protocol.md
        and docs/results.md name a checkpoint by."""
        return state_digest(self.network).hexdigest()[:16]

    def save(self, path: Path, **info) -> None:
        """Write the checkpoint atomically (temporary file, then rename)."""
        payload = {
            "kind": CHECKPOINT_KIND,
            "version": CHECKPOINT_VERSION,
            "config": asdict(self.config),
            "normaliser": self.normaliser.state_dict(),
            "rate": self.rate,
            "state_dict": self.network.state_dict(),
            "info": info,
        }
        atomic_write(path, lambda handle: torch.save(payload, handle))

    @classmethod
    def load(cls, path: str | Path | None = None, device: str | torch.device = "cpu") -> "TrainedEstimator":
        """Load a checkpoint (None: the one shipped in the package), in eval mode."""
        path = Path(path) if path is not None else SHIPPED_CHECKPOINT
        payload = load_saved(path, "estimator checkpoint", "kind", CHECKPOINT_KIND, CHECKPOINT_VERSION,
                             map_location=device, weights_only=False)
        config = _config_of(path, payload["config"])
        estimator = cls(config, Normaliser.from_state_dict(payload["normaliser"]), payload["rate"])
        try:
            estimator.network.load_state_dict(payload["state_dict"])
        except RuntimeError as error:
            first = str(error).strip().splitlines()[-1].strip()
            raise CheckpointError(f"{path}: weights do not fit the network of its config: {first}") from None
        estimator.info = payload.get("info", {})
        return estimator.to(device).eval()


def _config_of(path: Path, saved: dict) -> EstimatorConfig:
    """The estimator config a checkpoint was saved with; CheckpointError naming the file and the
    key where it is not one this version of phase_rl knows."""
    raw = dict(saved)
    # checkpoints saved before the centre's hand-over and the first-cycle options were added
    # were trained without them (off, the defaults of their time)
    features = {"handover_s": None, "half_cycle_centre": False, "harmonic_centre": False, "drift_gate": False,
                "cycle_timing": "crossings", **raw.pop("features", {})}
    # an option removed after commit 3eb1a25 (a rejected experiment): dropped where it was off
    if features.pop("whole_cycle_centre", False):
        raise CheckpointError(f"{path}: saved with model.features.whole_cycle_centre=True, which this version of "
                              "phase_rl no longer implements (a checkpoint of an earlier version)")
    for where, values, schema in (("model", raw, EstimatorConfig), ("model.features", features, FeatureConfig)):
        unknown = sorted(set(values) - {f.name for f in fields(schema)})
        if unknown:
            raise CheckpointError(f"{path}: saved with {where}.{unknown[0]}, which this version of phase_rl "
                                  "does not have (a checkpoint of another version)")
    try:
        return EstimatorConfig(**raw, features=FeatureConfig(**features))
    except PhaseRLError as error:
        raise CheckpointError(f"{path}: {error}") from None


def estimator_config_from(cfg_model) -> EstimatorConfig:
    """The dataclass from a (possibly OmegaConf) ``model`` config."""
    if isinstance(cfg_model, EstimatorConfig):
        return cfg_model
    return OmegaConf.to_object(cfg_model) if OmegaConf.is_config(cfg_model) else EstimatorConfig(**cfg_model)
