"""Learning a controller while the loop runs, and handing it to the RTC between two frames.

:class:`OnlineLearner` is told of every processed frame. Every ``update_frames``
frames, once the telemetry holds ``min_frames``, it fits a controller on the most
recent window (``learning.learn_controller``) and checks its closed loop with the
project's pole check (``ArmaBank`` with the loop model). The RTC takes the
outcome at the start of a later frame (:meth:`OnlineLearner.take`): a checked
controller is swapped in, continuing from the loop's past; a refused one is
reported, and the controllers in use stay.

Where the fit runs:

- ``background=False`` (lockstep): in the caller's thread, at the frame it is due;
  simulated time stops meanwhile, so a run is reproducible bit for bit.
- ``background=True`` (real time): in a worker *process* (the fit is Python and
  numpy work of up to seconds, which in a thread would take the GIL from the
  frames); frames go on with the current controllers until the result is there,
  and no new fit starts while one runs.
"""
from __future__ import annotations

import multiprocessing
import os
import signal
import threading
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass

import numpy as np

from .controllers import ArmaBank
from .learning import LearningConfig, learn_controller
from .telemetry import PolTelemetry
from .transfer import LoopModel


@dataclass(frozen=True)
class Update:
    """The outcome of one fit: ``bank`` to swap in, or ``refused`` with why (``bank`` None)."""

    fit_index: int
    frames_used: int
    bank: ArmaBank | None
    refused: str = ""


def _import_learning() -> int:
    """The worker's first job, at start: the fitting code imported (this module's imports) before any
    fit. Returns the worker's process id (:meth:`OnlineLearner.close` stops it)."""
    return os.getpid()


def fit_and_check(config: LearningConfig, pol_m: np.ndarray, loop: LoopModel, fit_index: int,
                  fixed: tuple[np.ndarray, np.ndarray] | None = None) -> Update:
    """One fit (``fixed``: the loop's fixed recursion, as ``learn_controller``) and its pole check, and
    the bank's stable delay when ``config.stable_delay_search_frames`` asks for it (kept in the bank:
    the frame callback that swaps it in does not search); any fault of the fit or of its result is a
    refusal (never raises)."""
    try:
        a, b = learn_controller(config, pol_m, loop, fixed)
        bank = ArmaBank(a, b, loop=loop)
        config.check_delay_margin(bank.a, bank.b, loop)
        if config.stable_delay_search_frames:
            bank.stable_delay_frames(config.stable_delay_search_frames)
    except (ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
        return Update(fit_index, pol_m.shape[0], None, f"{type(exc).__name__}: {exc}")
    return Update(fit_index, pol_m.shape[0], bank)


# The worker's niceness: its imports and fits yield the cores to the loop's threads.
_WORKER_NICENESS = 10
# Bound on the wait for the worker's pid: a fit runs after the worker's first job, which gives it.
_WORKER_START_S = 5.0


def _start_worker() -> None:
    os.nice(_WORKER_NICENESS)


class OnlineLearner:
    """Periodic fits of a learned controller from a :class:`PolTelemetry`.

    Parameters
    ----------
    config : LearningConfig
    loop : LoopModel
    update_frames : int
        Processed frames between two fits, >= 1.
    min_frames : int
        Telemetry rows before the first fit, >= 1.
    background : bool
        Fit in a worker process (real time) instead of the caller's thread (lockstep).
    max_fits : int
        Fits after which the controller in use stays (frozen); 0 = no limit.
    fit : callable, optional
        ``fit(config, pol_m, loop, fit_index, fixed) -> Update``, :func:`fit_and_check` by default
        (a module-level function: a worker process pickles it).
    fixed : ArmaBank, optional
        The fixed controllers the loop starts with, which a fit keeps for the modes where
        it finds nothing clearly better (``learn_controller``).
    """

    def __init__(self, config: LearningConfig, loop: LoopModel, update_frames: int, min_frames: int,
                 background: bool, fit=fit_and_check, max_fits: int = 0, fixed: ArmaBank | None = None):
        if update_frames < 1 or min_frames < 1:
            raise ValueError(f"update_frames and min_frames must be >= 1, got {update_frames}, {min_frames}")
        self.config = config
        self.loop = loop
        self.update_frames = int(update_frames)
        self.min_frames = int(min_frames)
        self.max_fits = int(max_fits)
        self._fit = fit
        self._fixed = None if fixed is None else (fixed.a.copy(), fixed.b.copy())
        self._since = 0
        self._fits = 0
        self._lock = threading.Lock()
        self._ready: Update | None = None
        self._generation = 0
        self._running: Future | None = None
        self._pool = None
        if background:
            # Started now, before the loop closes: spawning the worker and its imports (about
            # 2 s) inside a frame callback stalled a real-time loop by 83 ms (bench_controller_swap).
            self._pool = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"),
                                             initializer=_start_worker)
            self._worker_pid = self._pool.submit(_import_learning)

    @property
    def fits_started(self) -> int:
        return self._fits

    def frame(self, telemetry: PolTelemetry) -> None:
        """One more processed frame in ``telemetry``: start a fit when one is due."""
        self._since += 1
        if self._since < self.update_frames or telemetry.count < self.min_frames:
            return
        if self.max_fits and self._fits >= self.max_fits:
            return
        if self._running is not None and not self._running.done():
            return
        self._since = 0
        self._fits += 1
        pol_m = telemetry.pol_m(self.config.window_frames)
        if self._pool is None:
            self._deliver(self._fit(self.config, pol_m, self.loop, self._fits, self._fixed))
            return
        generation = self._generation
        self._running = self._pool.submit(self._fit, self.config, pol_m, self.loop, self._fits, self._fixed)
        self._running.add_done_callback(lambda future: self._on_done(future, generation))

    def _on_done(self, future: Future, generation: int) -> None:
        if future.cancelled():
            return
        exc = future.exception()
        if exc is not None:  # the worker itself failed (e.g. killed): a refusal, the loop goes on
            self._deliver(Update(self._fits, 0, None, f"fit worker failed: {type(exc).__name__}: {exc}"), generation)
        else:
            self._deliver(future.result(), generation)

    def _deliver(self, update: Update, generation: int | None = None) -> None:
        with self._lock:
            # A fit on telemetry from before a restart is not the loop's any more.
            if generation is None or generation == self._generation:
                self._ready = update

    def take(self) -> Update | None:
        """The outcome of the last finished fit not taken yet (None if none)."""
        with self._lock:
            update, self._ready = self._ready, None
        return update

    def restart(self) -> None:
        """The telemetry was reset: count the update period again from now; drop an outcome not taken."""
        self._since = 0
        with self._lock:
            self._ready = None
            self._generation += 1

    def close(self) -> None:
        """Stop the worker, and with it a fit in progress, whose outcome no loop will take.

        An LQG fit takes seconds (6 s on 231 frames of 10 modes here, longer at the
        worker's niceness beside a running loop): waiting for it outlasted the node's
        stop timeout, and the supervisor killed the whole process (SIGKILL). The worker
        running a fit is stopped (SIGTERM); the pool is then shut down and joined, so
        that no worker is left behind.
        """
        if self._pool is None:
            return
        if self._running is not None and not self._running.done():
            try:
                os.kill(self._worker_pid.result(timeout=_WORKER_START_S), signal.SIGTERM)
            except (TimeoutError, BrokenProcessPool, ProcessLookupError):
                pass   # no worker to stop: it never started, or is gone already
        self._pool.shutdown(wait=True, cancel_futures=True)
