"""The live loops' waits: asleep, then polling for the last busy_wait_s before a sample is due."""

import time

import numpy as np
import pytest

from phase_rl.serving.pacing import BLOCKING_TIMEOUT_S, POLL_PERIODS, Pacer


class Inlet:
    """pull_chunk of a stream whose next sample arrives at ``arrives`` (perf_counter seconds)."""

    def __init__(self, arrives: float | None):
        self.arrives, self.timeouts = arrives, []

    def pull_chunk(self, timeout, max_samples=1):
        self.timeouts.append(timeout)
        if self.arrives is None:
            time.sleep(timeout)
            return np.empty((0, 3)), []
        wait = self.arrives - time.perf_counter()
        if wait > timeout:
            time.sleep(timeout)
            return np.empty((0, 3)), []
        time.sleep(max(wait, 0.0))
        return np.zeros((1, 3)), [self.arrives]


@pytest.mark.parametrize("busy_wait_s", [0.0, 0.004])
def test_sleep_until_returns_at_the_due_time(busy_wait_s):
    pacer = Pacer(100.0, busy_wait_s)
    lateness = []
    for _ in range(7):
        due = time.perf_counter() + 0.01
        pacer.sleep_until(due)
        lateness.append(time.perf_counter() - due)
    assert min(lateness) >= 0
    if busy_wait_s:  # polled: no scheduler wake-up between the due time and the return
        assert np.median(lateness) < 0.002


def test_pull_sleeps_then_polls_until_the_sample_arrives():
    pacer = Pacer(100.0, 0.004)
    last = time.perf_counter()
    inlet = Inlet(arrives=last + pacer.period)
    _, stamps = pacer.pull(inlet.pull_chunk, last, max_samples=4)
    assert stamps == [inlet.arrives]
    assert inlet.timeouts[0] == pytest.approx(pacer.period - 0.004, abs=2e-3)  # asleep first
    assert len(inlet.timeouts) > 1 and set(inlet.timeouts[1:]) == {0.0}  # then polled


def test_pull_blocks_without_busy_wait_or_a_known_arrival():
    for pacer, last in ((Pacer(100.0, 0.0), time.perf_counter()), (Pacer(100.0, 0.004), None)):
        inlet = Inlet(arrives=time.perf_counter() + 0.005)
        _, stamps = pacer.pull(inlet.pull_chunk, last)
        assert stamps and inlet.timeouts == [BLOCKING_TIMEOUT_S]


def test_a_stalled_stream_is_polled_for_a_bounded_time_then_waited_for_asleep():
    pacer = Pacer(100.0, 0.004)
    last = time.perf_counter()
    inlet = Inlet(arrives=None)
    start = time.perf_counter()
    _, stamps = pacer.pull(inlet.pull_chunk, last)
    assert not stamps and inlet.timeouts[-1] == BLOCKING_TIMEOUT_S
    polled = time.perf_counter() - start - BLOCKING_TIMEOUT_S
    assert polled < (1 + POLL_PERIODS) * pacer.period + 0.02


def test_a_negative_busy_wait_is_refused():
    with pytest.raises(ValueError, match="busy_wait_s"):
        Pacer(100.0, -1.0)
