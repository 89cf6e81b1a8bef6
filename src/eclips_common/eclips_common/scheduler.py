"""Actions at wall-clock times, on a thread of their own.

rclpy timers are too costly to pace a 1 kHz loop on two cores: with the
EventsExecutor a periodic 1 kHz timer costs about 80 us of CPU a tick and a
one-shot timer (create, fire, destroy) about 200 us (measured here), and under
load a periodic timer drops ticks. A sleeping thread costs a wake-up. Actions
run on that thread, one at a time, in time order; rclpy publishers may be used
from it (publishing is thread-safe), the node's executor keeps the callbacks.
The nodes of one process share one such thread (``node.process_scheduler``):
one wake-up a frame instead of one per node, and the GIL is not passed between
them.
"""
from __future__ import annotations

import contextlib
import heapq
import itertools
import threading
import time
from typing import Callable


class WallClockScheduler:
    """Run callables at given ``time.time()`` instants, in order, on one thread.

    Parameters
    ----------
    on_error : callable(Exception), optional
        Called (on the scheduler thread) with any exception an action raises;
        the scheduler goes on with the next action. Default: re-raise, which
        ends the thread.
    name : str
        Thread name (shows in profilers).
    lock : context manager, optional
        Held while each action runs (the process's lock of :mod:`.intra`).

    Notes
    -----
    :meth:`trace` marks each action's times in a time log: what the latency
    benchmark splits the thread's time with (busy on a CPU, off it inside an
    action, waiting for the lock, or woken late).
    """

    def __init__(self, on_error: Callable[[Exception], None] | None = None, name: str = "wall-clock",
                 lock=None):
        self._on_error = on_error
        self._lock = contextlib.nullcontext() if lock is None else lock
        self._heap: list = []
        self._order = itertools.count()
        self._wake = threading.Condition()
        self._stopped = False
        self._times = None
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def call_at(self, time_s: float, action: Callable[[], None]) -> None:
        """Run ``action()`` at wall-clock ``time_s`` (at once if it has passed)."""
        with self._wake:
            heapq.heappush(self._heap, (time_s, next(self._order), action))
            self._wake.notify()

    def trace(self, times) -> None:
        """Mark every later action in ``times`` (an ``eclips_common.timing_log.FrameTimeLog``), indexed by action count.

        Wall clock: ``rt_due`` (when it was asked for), ``rt_start`` (when the
        thread took it), ``rt_locked`` (lock held), ``rt_end``; the thread's CPU
        clock (``time.thread_time``): ``rt_cpu_start``, ``rt_cpu_end``.
        """
        self._times = times if times.enabled else None

    def pending(self) -> int:
        with self._wake:
            return len(self._heap)

    def stop(self, timeout_s: float = 1.0) -> None:
        """Stop after the running action; actions not yet due are dropped."""
        with self._wake:
            self._stopped = True
            self._wake.notify()
        if threading.current_thread() is not self._thread:
            self._thread.join(timeout_s)

    def _run(self) -> None:
        count = itertools.count()
        while True:
            with self._wake:
                while not self._stopped:
                    if not self._heap:
                        self._wake.wait()
                        continue
                    wait_s = self._heap[0][0] - time.time()
                    if wait_s <= 0:
                        break
                    self._wake.wait(wait_s)
                if self._stopped:
                    return
                due_s, _, action = heapq.heappop(self._heap)
            times = self._times
            if times is not None:
                index = next(count)
                times.mark("rt_due", index, due_s)
                times.mark("rt_start", index, time.time())
                times.mark("rt_cpu_start", index, time.thread_time())
            try:
                with self._lock:
                    if times is not None:
                        times.mark("rt_locked", index, time.time())
                    action()
            except Exception as error:  # reported, and the loop goes on with the next action
                if self._on_error is None:
                    raise
                self._on_error(error)
            finally:
                if times is not None:
                    times.mark("rt_end", index, time.time())
                    times.mark("rt_cpu_end", index, time.thread_time())
