"""The ring buffer between the capture thread and the stacker (sssi_capture/ringbuffer.py)."""
import threading
import time

import pytest

from sssi_capture.ringbuffer import Closed, OverflowPolicy, RingBuffer


def test_ring_block_policy_waits_and_loses_nothing():
    rb = RingBuffer(2, OverflowPolicy.BLOCK)
    rb.put(1)
    rb.put(2)
    with pytest.raises(TimeoutError):
        rb.put(3, timeout_s=0.05)
    got = []

    def consume():
        while True:
            try:
                got.append(rb.get(timeout_s=1))
            except Closed:
                return

    th = threading.Thread(target=consume)
    th.start()
    for i in range(3, 50):
        rb.put(i, timeout_s=1)
    rb.close()
    th.join()
    assert got == list(range(1, 50))
    assert rb.stats.dropped == 0 and rb.stats.high_water == 2


class _F:
    def __init__(self, seq):
        self.seq = seq


def test_ring_drop_oldest_counts_every_drop():
    rb = RingBuffer(3, OverflowPolicy.DROP_OLDEST)
    dropped = [rb.put(_F(i)) for i in range(10)]
    assert [d.seq for d in dropped if d is not None] == list(range(7))
    assert rb.stats.dropped == 7 and rb.stats.dropped_seqs == list(range(7))
    assert [rb.get(0).seq for _ in range(3)] == [7, 8, 9]
    rb.close()
    with pytest.raises(Closed):
        rb.get(0)
    with pytest.raises(Closed):
        rb.put(_F(11))


def test_ring_get_times_out_when_nothing_arrives():
    rb = RingBuffer(1)
    t0 = time.monotonic()
    with pytest.raises(TimeoutError):
        rb.get(timeout_s=0.05)
    assert time.monotonic() - t0 >= 0.04
    with pytest.raises(ValueError):
        RingBuffer(0)
