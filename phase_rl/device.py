"""The torch device of a run, checked against what this machine has."""

from __future__ import annotations

from typing import Any

import torch

from phase_rl.errors import PhaseRLError


def resolve_device(device: Any, key: str = "device") -> torch.device:
    """``device`` as a ``torch.device``; a one-line PhaseRLError naming ``key`` if it is not one
    this machine has (a malformed string, or ``cuda`` without CUDA)."""
    try:
        dev = torch.device(device if isinstance(device, torch.device) else str(device))
    except (RuntimeError, TypeError, ValueError):
        raise PhaseRLError(f"{key}: {device!r} is not a torch device; use 'cpu' or 'cuda' (or 'cuda:N')") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise PhaseRLError(f"{key}: {device!r} asked for, but CUDA is not available on this machine; use 'cpu'")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise PhaseRLError(f"{key}: {device!r}, but this machine has {torch.cuda.device_count()} CUDA device(s)")
    elif dev.type != "cpu":
        raise PhaseRLError(f"{key}: {device!r} is not supported; use 'cpu' or 'cuda' (or 'cuda:N')")
    return dev
