"""The DQN agent's Q-network (Grotta et al. 2024: 3 → 128 → 64 → 11, ReLU) and its checkpoints.

A checkpoint is a ``torch.save`` dict holding the network weights and what is needed to
rebuild and check it: the action list (Δω, rad/s), the hidden sizes, the observation key,
the name and config of the env it was trained on, and the trainer config.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torchrl.data import Categorical
from torchrl.modules import MLP, QValueActor

from phase_rl.errors import CheckpointError
from phase_rl.run import atomic_write, load_saved

CHECKPOINT_FORMAT = "phase_rl.dqn/1"
OBSERVATION_SIZE = 3  # (arg q, 1 - |q|, omega_a)
SHIPPED_DIR = Path(__file__).resolve().parent.parent / "checkpoints"


def shipped_checkpoint(group: str) -> Path:
    """Path of the shipped agent of ``group`` (phase_rl/checkpoints/dqn_<group>.pt)."""
    return SHIPPED_DIR / f"dqn_{group}.pt"


def make_qnet(n_actions: int, hidden_sizes: Sequence[int] = (128, 64), in_features: int = OBSERVATION_SIZE) -> nn.Module:
    return MLP(
        in_features=in_features,
        out_features=n_actions,
        num_cells=list(hidden_sizes),
        activation_class=nn.ReLU,
    )


def make_qvalue_actor(
    n_actions: int,
    hidden_sizes: Sequence[int] = (128, 64),
    *,
    in_key: str = "observation",
    spec: Categorical | None = None,
) -> QValueActor:
    """``QValueActor`` over the MLP: reads ``in_key``, writes ``action_value``, ``chosen_action_value``, ``action``."""
    net = make_qnet(n_actions, hidden_sizes)
    if spec is None:
        spec = Categorical(n_actions)
    return QValueActor(net, in_keys=[in_key], spec=spec, action_space="categorical")


def greedy_numpy(qnet: nn.Module) -> Callable[[np.ndarray], int]:
    """The greedy action (argmax of the Q-values) of the network of :func:`make_qnet` (Linear
    layers and ReLUs) on one observation ``[3]``, computed in numpy float32 from its weights:
    the live agent's decision without torch's per-operation dispatch, which a live loop pays on
    cold caches (docs/speed.md). It agrees with ``qnet(observation).argmax(-1)`` (tested)."""
    layers = [(m.weight.detach().cpu().numpy().T.copy(), m.bias.detach().cpu().numpy().copy())
              for m in qnet.modules() if isinstance(m, nn.Linear)]
    others = {type(m) for m in qnet.modules() if not list(m.children())} - {nn.Linear, nn.ReLU}
    if others:
        raise ValueError(f"greedy_numpy: the network has {sorted(t.__name__ for t in others)} layers; only Linear and ReLU")
    *hidden, (last_weight, last_bias) = layers

    def greedy(observation: np.ndarray) -> int:
        x = np.asarray(observation, dtype=np.float32)
        for weight, bias in hidden:
            x = np.maximum(x @ weight + bias, 0.0)
        return int(np.argmax(x @ last_weight + last_bias))

    return greedy


def save_agent(path: str | Path, actor: QValueActor, *, actions: Sequence[float], hidden_sizes: Sequence[int],
               env_name: str, env_config: dict[str, Any] | None = None, trainer_config: dict[str, Any] | None = None,
               extra: dict[str, Any] | None = None) -> Path:
    """Write the agent's checkpoint (atomic rename)."""
    payload = {
        "format": CHECKPOINT_FORMAT,
        "state_dict": {k: v.detach().cpu().clone() for k, v in actor.module[0].module.state_dict().items()},
        "actions": [float(a) for a in actions],
        "hidden_sizes": [int(h) for h in hidden_sizes],
        "in_key": "observation",
        "env_name": env_name,
        "env_config": env_config or {},
        "trainer_config": trainer_config or {},
        **(extra or {}),
    }
    return atomic_write(path, lambda handle: torch.save(payload, handle))


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """The checkpoint dict; CheckpointError naming the file if missing or not ours."""
    return load_saved(Path(path), "DQN checkpoint", "format", CHECKPOINT_FORMAT)


def load_agent(path: str | Path, actions: Sequence[float] | None = None, *, spec: Categorical | None = None) -> QValueActor:
    """Rebuild the greedy ``QValueActor`` of a checkpoint.

    ``actions``: the env's action list; a checkpoint with another number of actions (or
    other values) raises CheckpointError naming the file.
    """
    payload = read_checkpoint(path)
    trained = payload["actions"]
    if actions is not None:
        actions = [float(a) for a in actions]
        if len(actions) != len(trained):
            raise CheckpointError(
                f"{path}: trained with {len(trained)} actions, the env has {len(actions)} (env.actions)"
            )
        if any(abs(a - b) > 1e-6 for a, b in zip(actions, trained)):
            raise CheckpointError(f"{path}: trained with actions {trained}, the env has {actions} (env.actions)")
    actor = make_qvalue_actor(len(trained), payload["hidden_sizes"], in_key=payload["in_key"], spec=spec)
    try:
        actor.module[0].module.load_state_dict(payload["state_dict"])
    except RuntimeError as error:
        raise CheckpointError(f"{path}: weights do not fit the network ({str(error).splitlines()[0]})") from None
    actor.eval()
    return actor
