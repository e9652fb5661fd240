"""Read ahead in a background thread: :class:`Prefetcher` runs an iterator in a thread with a bounded queue.

The reader (file reads, PNG / JPEG decoding) then overlaps the consumer (tracking, filtering). OpenCV's
decoders, zlib / ISA-L inflate and most NumPy kernels release the GIL, so on two cores decoding costs
the consumer almost nothing; on one core it gains nothing and costs little (a queue hand-off per batch).

```python
from vio.io.prefetch import Prefetcher
from vio.types import CameraFrame

with Prefetcher(seq.events(decode=True), depth=4, batch_until=lambda ev: isinstance(ev, CameraFrame)) as events:
    for ev in events:        # the same items in the same order as seq.events(decode=True)
        ...
```

Guarantees: the items come out exactly as the source yields them; an exception raised by the source is
re-raised by ``next()`` after the items yielded before it (with its traceback), and the iteration ends
there; :meth:`Prefetcher.close` (also on leaving the ``with`` block, on an exception or
``KeyboardInterrupt`` in the consumer, and at garbage collection) stops the thread, which closes the
source generator in its own thread (so its ``finally`` blocks run) and exits.

Items are handed over in batches: a batch ends after an item for which ``batch_until(item)`` is true (or
after ``max_batch`` items), and the queue holds at most ``depth`` batches. For ``Sequence.events()``,
ending batches at frames bounds the read-ahead in frames (memory: ``depth`` decoded frames) however
many IMU samples lie between them, and costs one hand-off per frame rather than per IMU sample.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
import weakref
from collections.abc import Callable, Iterable, Iterator
from typing import Generic, TypeVar

from vio.errors import ConfigError

log = logging.getLogger(__name__)

T = TypeVar("T")

#: How often a blocked producer checks whether it should stop [s].
_POLL_S = 0.05


class _End:
    """Queue marker: the source is exhausted (``error`` None) or raised ``error``."""

    __slots__ = ("error",)

    def __init__(self, error: BaseException | None = None) -> None:
        self.error = error


def _drain(q: queue.Queue) -> None:
    try:
        while True:
            q.get_nowait()
    except queue.Empty:
        pass


class _Producer(Generic[T]):
    """The background thread's side. It holds no reference to its :class:`Prefetcher`, so an abandoned
    prefetcher can be garbage-collected (which stops the thread)."""

    def __init__(self, source: Iterable[T], q: queue.Queue, stop: threading.Event,
                 batch_until: Callable[[T], bool] | None, max_batch: int) -> None:
        self.source, self.queue, self.stop = source, q, stop
        self.batch_until, self.max_batch = batch_until, max_batch

    def put(self, entry: list[T] | _End) -> bool:
        """Hand ``entry`` to the consumer; False when asked to stop first."""
        while not self.stop.is_set():
            try:
                self.queue.put(entry, timeout=_POLL_S)
                return True
            except queue.Full:
                continue
        return False

    def run(self) -> None:
        batch: list[T] = []
        it: Iterator[T] | None = None
        end = _End()
        try:
            it = iter(self.source)
            for item in it:
                batch.append(item)
                if self.batch_until is None or self.batch_until(item) or len(batch) >= self.max_batch:
                    if not self.put(batch):
                        return
                    batch = []
                if self.stop.is_set():
                    return
        except BaseException as e:  # noqa: BLE001 - handed to the consumer, re-raised there
            end = _End(e)
        finally:
            close = getattr(it, "close", None)
            if close is not None:
                try:
                    close()  # runs the generator's finally blocks in this thread
                except Exception:  # noqa: BLE001
                    log.debug("closing the prefetched source failed", exc_info=True)
        if batch and not self.put(batch):  # the items before the end (or the error) come first
            return
        self.put(end)


def _shutdown(stop: threading.Event, q: queue.Queue) -> None:
    stop.set()
    _drain(q)


class Prefetcher(Generic[T]):
    """Iterate over ``source`` in a background thread, ``depth`` batches ahead (see the module docstring).

    ``wait_s`` accumulates the time ``next()`` spent waiting for the thread (0 when the reader keeps
    ahead of the consumer); ``batches`` counts the batches handed over.
    """

    def __init__(self, source: Iterable[T], depth: int = 4, *, batch_until: Callable[[T], bool] | None = None,
                 max_batch: int = 256, name: str = "vio-prefetch") -> None:
        if depth < 1 or max_batch < 1:
            raise ConfigError("depth and max_batch must be >= 1")
        self._queue: queue.Queue[list[T] | _End] = queue.Queue(maxsize=depth)
        self._stop = threading.Event()
        self._pending: list[T] = []
        self._pos = 0
        self._done = False
        self.wait_s = 0.0
        self.batches = 0
        producer = _Producer(source, self._queue, self._stop, batch_until, max_batch)
        self._thread = threading.Thread(target=producer.run, name=name, daemon=True)
        self._finalizer = weakref.finalize(self, _shutdown, self._stop, self._queue)
        self._thread.start()

    def __iter__(self) -> Iterator[T]:
        return self

    def __next__(self) -> T:
        while self._pos >= len(self._pending):
            if self._done:
                raise StopIteration
            t = time.perf_counter()
            entry = self._queue.get()
            self.wait_s += time.perf_counter() - t
            if isinstance(entry, _End):
                self._done = True
                self._thread.join()
                if entry.error is not None:
                    raise entry.error
                raise StopIteration
            self._pending, self._pos = entry, 0
            self.batches += 1
        item = self._pending[self._pos]
        self._pos += 1
        if self._pos == len(self._pending):
            self._pending, self._pos = [], 0  # drop the batch's references: the consumer owns its items
        return item

    def close(self, timeout: float = 5.0) -> None:
        """Stop the thread and wait for it (at most ``timeout`` s); further ``next()`` calls end the iteration."""
        self._done = True
        self._pending, self._pos = [], 0
        deadline = time.perf_counter() + timeout
        while True:
            _shutdown(self._stop, self._queue)  # unblocks a producer waiting on a full queue
            self._thread.join(_POLL_S)
            if not self._thread.is_alive():
                break
            if time.perf_counter() > deadline:
                log.warning("prefetch thread %s did not stop (its source is blocked)", self._thread.name)
                break
        _drain(self._queue)

    @property
    def alive(self) -> bool:
        """Whether the background thread is still running."""
        return self._thread.is_alive()

    def __enter__(self) -> Prefetcher[T]:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
