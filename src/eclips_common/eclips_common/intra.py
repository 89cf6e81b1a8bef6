"""Intra-process delivery: the nodes of one process hand each other messages by direct calls.

In a composed real-time deployment the four loop nodes share one process, but
Fast DDS still carries every message between them: a publish, a wake-up of the
executor's thread, a take, and the GIL passed between the executor and the
real-time thread four times a frame. Measured with ``benchmarks/bench_loop.py``
(64 px, composed, recorder on), that traffic, not the physics, kept the
loop under 300 Hz.

An :class:`IntraProcessBus` does what rclcpp's intra-process manager does for
C++ components: a publisher of a topic that nodes of its own process read
calls their callbacks itself, and DDS carries the message only to readers in
other processes (the recorder). The bus hands on whatever the publisher gives
it: the loop's publishers give the field values a DDS reader would decode
(:meth:`eclips_common.wire.WireCodec.normalize`), so that nothing is encoded or
decoded between the nodes of a process.
So a frame runs from the telescope's tick to the DM's command on the one
real-time thread.

Rules, the same whatever the topic:

- **One callback at a time in the process.** Every delivery, every real-time
  action and every executor callback of the process's nodes runs under
  :attr:`IntraProcessBus.lock`: node code runs as one thread would run it,
  as under one executor.
- **Callbacks do not nest.** A message published from inside a callback is
  queued, and the outermost delivery on that thread runs the queue in order
  (first published, first delivered). A frame's chain of
  image -> command -> DM state is a loop, not a recursion, and each callback
  finishes before the next one starts, as under an executor.
- **A topic a node of the process publishes is read from that node only.** Its
  readers in the process keep no DDS subscription (:meth:`IntraProcessBus.seal`);
  a second publisher of the topic in another process is not heard. The loop
  has one publisher per topic.
- **In lockstep, a few frames a task.** There a delivery at once would run the
  whole series inside the first callback: the answer to frame k reaches the
  telescope before its publish of frame k returns. So the telescope publishes
  ``lockstep_frames_per_task`` frames (8) per executor task
  (:meth:`eclips_common.node.LoopNode.post`) and posts the next task, and the
  executor runs its timers, the status and a stop request between tasks. The
  series, and every byte recorded, stay those of the DDS deployments
  (``tests/test_deployments.py``).
"""
from __future__ import annotations

import collections
import functools
import threading
from typing import Callable


class IntraProcessBus:
    """Direct delivery between the nodes of one process, and the lock that serializes them.

    A bus starts open: publishers :meth:`advertise` and readers :meth:`subscribe`
    while the nodes are built. :meth:`seal` then decides, for the whole process,
    whether messages go by direct calls (``direct=True``) or stay on DDS.
    """

    def __init__(self):
        self.lock = threading.RLock()
        self._subscribers: dict[str, list[Callable[[object], None]]] = {}
        self._dds_subscriptions: dict[str, list[tuple[object, object]]] = {}
        self._advertised: set[str] = set()
        self._direct: dict[str, tuple[Callable[[object], None], ...]] = {}
        self._sealed = False
        self._thread = threading.local()

    def advertise(self, topic: str) -> None:
        """A node of this process publishes ``topic``."""
        self._refuse_if_sealed(topic)
        self._advertised.add(topic)

    def subscribe(self, topic: str, take: Callable[[object], None], node=None, dds_subscription=None) -> None:
        """A node of this process reads ``topic`` with ``take(message)``.

        ``dds_subscription`` (of ``node``) is destroyed at :meth:`seal` when the
        topic is delivered directly, so that no message reaches ``take`` twice.
        """
        self._refuse_if_sealed(topic)
        self._subscribers.setdefault(topic, []).append(take)
        if dds_subscription is not None:
            self._dds_subscriptions.setdefault(topic, []).append((node, dds_subscription))

    def seal(self, direct: bool) -> list[str]:
        """End the set-up; with ``direct``, deliver every topic both published and read here directly.

        Returns the topics delivered directly, in name order.
        """
        self._sealed = True
        if direct:
            for topic in sorted(self._advertised & set(self._subscribers)):
                self._direct[topic] = tuple(self._subscribers[topic])
                for node, subscription in self._dds_subscriptions.get(topic, ()):
                    node.destroy_subscription(subscription)
        return sorted(self._direct)

    def readers(self, topic: str) -> int:
        """How many readers in the process ``topic`` is delivered to directly."""
        return len(self._direct.get(topic, ()))

    def deliver(self, topic: str, data) -> None:
        """Hand the message ``data`` to every direct reader of ``topic``: now, or after the callback running on this thread.

        An exception from a reader empties this thread's queue (the frame's chain
        is broken) and propagates to the outermost publisher.
        """
        readers = self._direct.get(topic)
        if not readers:
            return
        with self.lock:
            queue = getattr(self._thread, "queue", None)
            if queue is not None:
                queue.extend((take, data) for take in readers)
                return
            queue = self._thread.queue = collections.deque((take, data) for take in readers)
            try:
                while queue:
                    take, message = queue.popleft()
                    take(message)
            finally:
                self._thread.queue = None

    def serialized(self, callback: Callable) -> Callable:
        """``callback`` run under the process's lock (for the executor's callbacks)."""
        @functools.wraps(callback)
        def locked(*args, **kwargs):
            with self.lock:
                return callback(*args, **kwargs)
        return locked

    def _refuse_if_sealed(self, topic: str) -> None:
        if self._sealed:
            raise RuntimeError(f"{topic}: the process's intra-process bus is sealed; publishers and "
                               "subscriptions of the loop are created with their nodes")


_BUS: IntraProcessBus | None = None


def install() -> IntraProcessBus:
    """Start a bus for this process's nodes (``run_nodes`` does, before it builds them)."""
    global _BUS
    _BUS = IntraProcessBus()
    return _BUS


def uninstall() -> None:
    global _BUS
    _BUS = None


def current() -> IntraProcessBus | None:
    """The process's bus, or None where nodes are built outside ``run_nodes`` (tests, tools)."""
    return _BUS
