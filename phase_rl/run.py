"""What every run shares: its directory, its results and the artifacts stages hand on."""

from __future__ import annotations

import json
import logging
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO, Callable

from phase_rl.errors import CheckpointError

log = logging.getLogger("phase_rl")
_UMASK = os.umask(0)
os.umask(_UMASK)


def atomic_write(path: Path, write: Callable[[BinaryIO], object]) -> Path:
    """Write ``path`` atomically: ``write(handle)`` fills a temporary file in the same folder,
    which is flushed to disk and renamed over ``path``; on any error it is removed, and
    ``path`` keeps its previous content (or stays absent)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; give the file the usual permissions
        with os.fdopen(fd, "wb") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically (:func:`atomic_write`)."""
    atomic_write(path, lambda handle: handle.write(text.encode("utf-8")))


def load_saved(path: Path, what: str, kind_key: str, kind: str, version: int | None = None, *,
               map_location="cpu", weights_only: bool = True) -> dict[str, Any]:
    """The dict a phase_rl writer saved at ``path`` with ``torch.save``: ``payload[kind_key] ==
    kind`` (and ``payload["version"] == version`` unless None). Otherwise a one-line
    CheckpointError naming the file and ``what`` it should be: missing, unreadable (truncated,
    foreign), not ours, or of another version."""
    import torch

    if not path.is_file():
        raise CheckpointError(f"{path}: {what} not found")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=weights_only)
    except Exception as error:  # noqa: BLE001 - a truncated or foreign file is the user's to fix
        raise CheckpointError(f"{path}: not a readable {what} ({type(error).__name__})") from None
    if not isinstance(payload, dict) or payload.get(kind_key) != kind:
        raise CheckpointError(f"{path}: not a phase_rl {what}")
    if version is not None and payload.get("version") != version:
        raise CheckpointError(f"{path}: {what} version {payload.get('version')}, this phase_rl reads {version}")
    return payload


def deep_merge(into: dict, update: dict) -> dict:
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(into.get(key), dict):
            deep_merge(into[key], value)
        else:
            into[key] = value
    return into


@dataclass
class Run:
    """A run directory with its ``results.json``, and artifacts handed from stage to stage."""

    dir: Path
    results: dict[str, Any] = field(default_factory=dict)
    artifacts: dict[str, Any] = field(default_factory=dict)

    def path(self, *parts: str) -> Path:
        target = self.dir.joinpath(*parts)
        target.parent.mkdir(parents=True, exist_ok=True)
        return target

    def record(self, results: dict[str, Any]) -> None:
        """Merge ``results`` into results.json (written at once, atomically)."""
        deep_merge(self.results, results)
        atomic_write_text(self.dir / "results.json", json.dumps(self.results, indent=2, sort_keys=True) + "\n")
