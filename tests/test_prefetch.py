"""vio.io.prefetch.Prefetcher: same items in the same order, errors at the right item, the thread stops."""

from __future__ import annotations

import gc
import threading
import time

import numpy as np
import pytest
from io_testutil import make_asl

from vio.errors import ConfigError, InputError
from vio.io.prefetch import Prefetcher
from vio.io.sequence import open_sequence
from vio.types import CameraFrame


def _wait_dead(thread: threading.Thread, timeout: float = 2.0) -> bool:
    thread.join(timeout)
    return not thread.is_alive()


@pytest.mark.parametrize("depth", [1, 3])
@pytest.mark.parametrize("batch_until", [None, lambda x: x % 7 == 0])
def test_same_items_same_order(depth, batch_until) -> None:
    items = list(range(1000))
    p = Prefetcher(iter(items), depth=depth, batch_until=batch_until, max_batch=50)
    assert list(p) == items
    assert _wait_dead(p._thread)
    assert list(p) == []  # exhausted stays exhausted


def test_error_raised_after_the_items_before_it() -> None:
    def reader():
        yield from range(10)
        raise InputError("bad line", file="data.csv", line=11)

    for batch_until in (None, lambda x: x == 4):  # also a partial batch pending at the error
        got = []
        p = Prefetcher(reader(), depth=2, batch_until=batch_until)
        with pytest.raises(InputError, match="bad line") as e:
            for x in p:
                got.append(x)
        assert got == list(range(10))
        assert e.value.line == 11
        assert _wait_dead(p._thread)
        with pytest.raises(StopIteration):
            next(p)


def test_close_stops_a_blocked_producer_and_closes_the_source() -> None:
    closed = threading.Event()

    def endless():
        try:
            i = 0
            while True:
                yield i
                i += 1
        finally:
            closed.set()

    p = Prefetcher(endless(), depth=2)
    assert [next(p) for _ in range(5)] == [0, 1, 2, 3, 4]
    time.sleep(0.1)  # the producer fills the queue and blocks
    assert p.alive
    p.close()
    assert not p.alive
    assert closed.is_set()  # the generator's finally block ran
    with pytest.raises(StopIteration):
        next(p)


def test_keyboard_interrupt_in_the_consumer_stops_the_thread() -> None:
    closed = threading.Event()

    def slow():
        try:
            yield from range(10**6)
        finally:
            closed.set()

    with pytest.raises(KeyboardInterrupt):
        with Prefetcher(slow(), depth=4) as p:
            for x in p:
                if x == 3:
                    raise KeyboardInterrupt
    assert not p.alive and closed.is_set()


def test_abandoned_prefetcher_is_collected_and_its_thread_stops() -> None:
    def endless():
        while True:
            yield np.zeros(10)

    p = Prefetcher(endless(), depth=2)
    next(p)
    thread = p._thread
    del p
    gc.collect()
    assert _wait_dead(thread)


def test_sequence_events_prefetched_equal_direct(tmp_path) -> None:
    seq = open_sequence(make_asl(tmp_path / "asl", n_frames=8))
    direct = list(seq.events(decode=True))
    with Prefetcher(seq.events(decode=True), depth=2, batch_until=lambda ev: isinstance(ev, CameraFrame)) as p:
        pref = list(p)
    assert len(pref) == len(direct) > 8
    for a, b in zip(direct, pref):
        assert type(a) is type(b) and a.t_ns == b.t_ns
        if isinstance(a, CameraFrame):
            assert a.images.keys() == b.images.keys() == {0, 1}  # decoded in the background thread
            for k in a.images:
                assert np.array_equal(a.images[k], b.images[k])
        else:
            assert np.array_equal(a.gyro, b.gyro) and np.array_equal(a.accel, b.accel)
    assert p.batches == 8  # one per frame (the IMU samples up to it, then the frame)


def test_bad_arguments() -> None:
    with pytest.raises(ConfigError):
        Prefetcher([], depth=0)
