"""The seeds and generators of the transforms' noise.

The env draws its initial phases and its frequency noise from a generator seeded with the
env's seed. A transform whose generator were seeded the same would repeat those draws a
sample or so apart, so that measurement noise and process noise were one and the same.
``noise_seed`` gives each noise stream a seed of its own, derived from the env's seed, so
that one seed still fixes everything an env draws (docs/decisions/040-noise-streams.md).
"""

from __future__ import annotations

import numpy as np
import torch

#: The transforms' noise streams; a stream's index is its spawn key, so never reorder them.
NOISE_STREAMS = ("motion", "phase_noise")


def noise_seed(seed: int, stream: str) -> int:
    """The seed of the noise stream ``stream`` of an env seeded ``seed``.

    ``numpy.random.SeedSequence`` with the stream's spawn key: independent of the env's own
    generator (seeded ``seed`` itself) and of the other streams, and the same on every run.
    """
    if stream not in NOISE_STREAMS:
        raise ValueError(f"noise_seed: unknown stream {stream!r}, expected one of {list(NOISE_STREAMS)}")
    sequence = np.random.SeedSequence(int(seed) % 2**64, spawn_key=(NOISE_STREAMS.index(stream) + 1,))
    return int(sequence.generate_state(1, np.uint64)[0])


def generator_on(generator: torch.Generator, seed: int, device: torch.device) -> torch.Generator:
    """``generator`` if it is on ``device``, else a new generator there seeded ``seed``.

    The noise is drawn on the device of the data; on the CPU a generator seeded ``seed`` gives
    the same draws bit for bit, so moving an env does not change its noise there.
    """
    if generator.device != torch.device(device):
        return torch.Generator(device=device).manual_seed(seed)
    return generator


def saved_generator(generator: torch.Generator) -> dict:
    """A generator as plain state (for a transform's ``get_extra_state``)."""
    return {"generator_state": generator.get_state(), "device": str(generator.device)}


def restored_generator(saved: dict) -> torch.Generator:
    """The generator of :func:`saved_generator`, where it was, in the state it was in."""
    generator = torch.Generator(device=saved["device"])
    generator.set_state(saved["generator_state"].cpu())
    return generator
