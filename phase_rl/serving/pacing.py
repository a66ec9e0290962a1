"""Waiting for a live stream's next sample without letting the CPU core fall asleep.

A core left idle between two samples (10 ms at 100 Hz) is halted; on a virtual machine another
guest may run on it meanwhile, and the next sample's work then starts on cold caches and takes
several times longer than back to back (docs/speed.md). A :class:`Pacer` with ``busy_wait_s > 0``
polls instead of sleeping for the last ``busy_wait_s`` before a sample is due, which keeps the
core awake through the sample's arrival, at the price of about ``busy_wait_s * rate`` of a core.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from phase_rl.errors import PhaseRLError

#: ``busy_wait_ms`` of ``python -m phase_rl.stream`` and ``python -m phase_rl.agent`` (docs/speed.md).
BUSY_WAIT_MS = 0.0
#: Polling stops this many periods after a sample was due (a stalled stream is waited for asleep).
POLL_PERIODS = 2.0
#: How long one blocking wait for a stalled stream lasts (s).
BLOCKING_TIMEOUT_S = 0.1


def check_busy_wait(busy_wait_ms: float) -> None:
    """The CLIs' one-line error of a bad ``busy_wait_ms``."""
    if not busy_wait_ms >= 0:
        raise PhaseRLError(f"busy_wait_ms={busy_wait_ms}: must be >= 0")


class Pacer:
    """When the samples of a stream at ``rate`` (Hz) are due, and how to wait for them."""

    def __init__(self, rate: float, busy_wait_s: float = 0.0):
        if busy_wait_s < 0:
            raise ValueError(f"busy_wait_s must be >= 0, got {busy_wait_s}")
        self.period, self.busy_wait_s = 1.0 / float(rate), float(busy_wait_s)

    def sleep_until(self, due: float) -> None:
        """Return at ``due`` (``time.perf_counter`` seconds): asleep, then polling the clock for the
        last ``busy_wait_s``."""
        rest = due - time.perf_counter() - self.busy_wait_s
        if rest > 0:
            time.sleep(rest)
        while time.perf_counter() < due:
            pass

    def pull(self, pull_chunk: Callable[..., tuple], last_arrival: float | None, **kwargs) -> tuple:
        """The next chunk of ``pull_chunk(timeout=..., **kwargs)`` (pylsl's ``StreamInlet.pull_chunk``),
        whose first sample is due one period after ``last_arrival`` (None: not known yet): asleep
        until ``busy_wait_s`` before it is due, then polling (``timeout=0``) until it comes or
        :data:`POLL_PERIODS` after it was due, then asleep in waits of :data:`BLOCKING_TIMEOUT_S`."""
        if self.busy_wait_s > 0 and last_arrival is not None:
            due = last_arrival + self.period
            rest = due - time.perf_counter() - self.busy_wait_s
            if rest > 0:
                values, stamps = pull_chunk(timeout=rest, **kwargs)
                if len(stamps):
                    return values, stamps
            stop = due + POLL_PERIODS * self.period
            while time.perf_counter() < stop:
                values, stamps = pull_chunk(timeout=0.0, **kwargs)
                if len(stamps):
                    return values, stamps
        return pull_chunk(timeout=BLOCKING_TIMEOUT_S, **kwargs)
