"""What every loop node shares: start-up, telemetry and the process entry point."""
from __future__ import annotations

import gc
import math
import os
import signal
import sys
import time

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future

from eclips_msgs.msg import LoopEvent, LoopStatus

from . import intra
from .msgconv import stamp_from_seconds
from .params import TIMING, Param, ParameterError, declare_parameters
from .qos import LOOP_QOS, RECORD_QOS, STATUS_QOS, TOPIC_EVENTS, TOPIC_STATUS
from .realtime import REALTIME_PRIORITY, set_process_priority
from .scheduler import WallClockScheduler
from .timing_log import FrameTimeLog
from .wire import WirePublisher, stamp_fields

#: Times LoopNode.rehearse runs a frame's code: CPython specialises a function's bytecode after a few calls.
REHEARSALS = 10
#: Shortest time [s] between two statuses published for state changes (see LoopNode.set_state).
STATE_STATUS_INTERVAL_S = 0.1

TIME_LOG_DIR = Param("time_log_dir", "", "write per-frame event times (and, in a process's first node, its "
                     "collections and real-time thread's actions) to <dir>/<node>.npz when the node stops "
                     "('' = off; for the latency benchmark)")


class LoopNode(Node):
    """A node of the loop that counts what it processes and publishes LoopStatus.

    Subclasses call :meth:`count_processed` (with the callback's start time) and
    :meth:`count_rejected` from their callbacks; the telemetry goes out at
    ``status_rate_hz`` on one shared topic, one message per node. ``times``
    keeps per-frame event times when ``time_log_dir`` is set.
    """

    def __init__(self, node_name: str, status_rate_hz: float = 1.0, **kwargs):
        super().__init__(node_name, **kwargs)
        self.state = "waiting"
        self.outputs = []
        self.frames_processed = 0
        self.frames_rejected = 0
        self.frames_late = 0
        self.frames_lost = 0
        self.last_frame_index = 0
        self._busy_total_s = 0.0
        self._busy_max_s = 0.0
        self.latency_last_s = 0.0
        self.last_message = ""
        # Per input topic: last message counter seen, and counters skipped (never arrived).
        self._input_last = {}
        self.inputs_lost = {}
        self.warnings_repeated = 0
        self._warned_s = {}
        self._state_status_s = -math.inf
        self._status_behind = False
        common = declare_parameters(self, [TIME_LOG_DIR, REALTIME_PRIORITY, TIMING])
        self.timing = common["timing"]
        log_dir = common["time_log_dir"]
        self.realtime_priority = common["realtime_priority"]
        self.times = FrameTimeLog(f"{log_dir}/{self.get_name()}.npz" if log_dir else "")
        self._scheduler = None
        self._status_pub = self.create_publisher(LoopStatus, TOPIC_STATUS, STATUS_QOS)
        self.events_pub = self.create_publisher(LoopEvent, TOPIC_EVENTS, LOOP_QOS)
        self._status_timer = self.create_timer(1.0 / status_rate_hz, self.publish_status)
        self._connect_timer = self.create_timer(0.05, self._check_connected)

    def add_output(self, publisher, subscribers: int = 1) -> None:
        """A publisher that must have ``subscribers`` matched readers before the loop starts."""
        if subscribers > 0:
            self.outputs.append((publisher, subscribers))

    def create_recorded_publisher(self, msg_type, topic: str, qos) -> WirePublisher:
        """A publisher of a topic the recorder writes: in lockstep it never outruns its readers.

        In lockstep nothing needs dropping (time waits for the loop), so the
        publisher waits for every reader's acknowledgement once per history depth
        (``WirePublisher`` ``ack_window``): a recorder behind by a full history
        slows the loop down instead of losing the oldest messages. In real time
        the loop never waits; what a reader misses, the recorder counts.
        """
        window = qos.depth if self.timing == "lockstep" else 0
        return WirePublisher(self, msg_type, topic, qos, ack_window=window,
                             on_ack_timeout=lambda message: self.warn("ack", message))

    def create_record_publisher(self, msg_type, topic: str, decimation: int, recorded: bool):
        """The publisher of a recorder topic (full frames, one in ``decimation``), or None for 0.

        In a recorded run the loop waits for the recorder on it before frame 0.
        """
        if not decimation:
            return None
        publisher = self.create_recorded_publisher(msg_type, topic, RECORD_QOS)
        if recorded:
            self.add_output(publisher)
        return publisher

    def outputs_connected(self) -> bool:
        return all(pub.get_subscription_count() >= count for pub, count in self.outputs)

    def _check_connected(self) -> None:
        """Leave "waiting" once every publisher in ``outputs`` has its matched subscribers.

        Seeing a subscriber in the ROS graph does not mean it is matched: a message
        published before the match is lost, which in lockstep stalls the loop. So
        the telescope waits for every node to report it is connected.
        """
        if self.outputs_connected():
            self._connect_timer.cancel()
            if self.state == "waiting":
                self.rehearse()
                self.state = "running"
            self.publish_status()

    def rehearse(self) -> None:
        """Run the code of a frame before the loop starts, changing no state (here: nothing to run).

        The first frames of a real-time run paid for all that ran for the first time
        (CPython's specialising interpreter, numpy's first calls, lazy caches): at 500 Hz,
        composed, frames 1, 2, 4 and 5 reached the RTC 6-7 ms old, past its controllers' stable
        delay, and were skipped (``benchmarks/bench_loop.py``). Nodes with work to do a
        frame override this. It runs once, as the node's outputs are matched and before
        the node reports "running": before the telescope, which waits for that, starts.
        """

    def set_state(self, state: str, message: str, severity: str) -> None:
        """Enter ``state``: log it (``severity`` info, warning or error), publish the status and a
        NODE_STATE event (the bag holds every transition).

        An overloaded loop flaps between states (safe hold, running, skipping): a 60 s
        run at 1 kHz recorded 742 transitions of the RTC and 222 of the DM, and the log
        lines and statuses of such flaps held 1.6-2.3 % of the loop thread's samples
        (``benchmarks/profile_frame.py --functions``), more the deeper the overload.
        So the log of an info or a warning goes through the per-second throttle of
        :meth:`warn` (counted in ``warnings_repeated``), and the status goes out at once
        unless one went out for a transition less than ``STATE_STATUS_INTERVAL_S`` ago;
        the next frame after that interval, or the periodic status, then carries the
        state. Errors are always logged, and the event of every transition is always
        published: the record misses none (a DM's trip was lost from it when a start-up
        flap had logged one).
        """
        self.state = state
        self.last_message = message
        # rclpy refuses two severities from one call site: one call each.
        if severity == "error":
            self.get_logger().error(message)
        else:
            self._log_throttled(f"state {state}", message, severity)
        self._status_behind = True
        self._publish_status_if_due()
        self.publish_event(LoopEvent.NODE_STATE, f"{self.get_name()}: {state}: {message}")

    def publish_event(self, kind: int, message: str) -> None:
        """A LoopEvent of ``kind`` about this node, now (the recorder writes it into the run's bag)."""
        event = LoopEvent(kind=kind, reporter=self.get_name(), node_name=self.get_name(), message=message)
        now_ns = time.time_ns()
        event.header.stamp.sec, event.header.stamp.nanosec = divmod(now_ns, 10**9)
        event.span_start_ns = now_ns
        self.events_pub.publish(event)

    def call_at(self, time_s: float, action) -> None:
        """Run ``action()`` at wall-clock ``time_s`` on the real-time thread.

        Real-time pacing (telescope frames, DM application) goes through a
        :class:`WallClockScheduler`, not rclpy timers (cost and dropped ticks, see
        its module); an action that raises is reported in the status and logged.
        The nodes of one process (``run_nodes``) share one real-time thread: with
        a thread each, the telescope's and the DM's threads and the executor's
        passed the GIL between them several times a frame (composed, 250 Hz:
        78 % of a core with a thread each, 58 % with one, ``bench_loop.py``).
        """
        if self._scheduler is None:
            bus = intra.current()
            if bus is None:
                self._scheduler = WallClockScheduler(name=f"{self.get_name()}-rt")
            else:
                self._scheduler = process_scheduler(bus)
        self._scheduler.call_at(time_s, lambda: self._run_scheduled(action))

    def _run_scheduled(self, action) -> None:
        try:
            action()
        except Exception as error:  # the node's own report; the thread goes on with the next action
            self._on_scheduled_error(error)

    def post(self, action) -> None:
        """Run ``action()`` as a new task of the node's executor, after the callbacks already due.

        Under the process's lock when the process has an intra-process bus
        (:mod:`.intra`), like the executor's other callbacks.
        """
        bus = intra.current()
        self.executor.create_task(action if bus is None else bus.serialized(action))

    def create_timer(self, timer_period_sec, callback, *args, **kwargs):
        """rclpy's, run under the process's lock when the process has an intra-process bus (:mod:`.intra`)."""
        bus = intra.current()
        return super().create_timer(timer_period_sec, callback if bus is None else bus.serialized(callback),
                                    *args, **kwargs)

    def create_subscription(self, msg_type, topic, callback, *args, **kwargs):
        """rclpy's, run under the process's lock when the process has an intra-process bus (:mod:`.intra`)."""
        bus = intra.current()
        return super().create_subscription(msg_type, topic, callback if bus is None else bus.serialized(callback),
                                           *args, **kwargs)

    def _on_scheduled_error(self, error: Exception) -> None:
        self.last_message = f"real-time action failed: {type(error).__name__}: {error}"
        self.get_logger().error(self.last_message, throttle_duration_sec=1.0)

    def drain(self, executor) -> None:
        """Called once a stop is requested, before the last status; nothing by default."""

    def exit_status(self) -> int:
        """Exit status of the node's process after a clean stop: 0, unless the node failed at its job."""
        return 0

    def destroy_node(self):
        # The process's shared thread outlives any one node: run_nodes stops it.
        if self._scheduler is not None and self._scheduler is not _PROCESS_SCHEDULER:
            self._scheduler.stop()
        return super().destroy_node()

    def count_processed(self, frame_index: int, started_s: float, others_s: float = 0.0) -> None:
        """Frame ``frame_index`` done; its callback started at ``started_s`` (perf_counter).

        ``others_s``: time of that callback spent in other nodes' callbacks
        (direct readers it ran, :attr:`WirePublisher.direct_readers_s`), not
        counted in this node's processing time.
        """
        busy_s = time.perf_counter() - started_s - others_s
        self.frames_processed += 1
        self.last_frame_index = frame_index
        self._busy_total_s += busy_s
        self._busy_max_s = max(self._busy_max_s, busy_s)
        if self._status_behind:
            self._publish_status_if_due()

    def _publish_status_if_due(self) -> None:
        """The status of a state change, unless one went out less than ``STATE_STATUS_INTERVAL_S`` ago."""
        now_s = time.monotonic()
        if now_s - self._state_status_s >= STATE_STATUS_INTERVAL_S:
            self._state_status_s = now_s
            self.publish_status()

    def count_rejected(self, reason: str, kind: str = "rejected") -> None:
        self.frames_rejected += 1
        self.warn(kind, reason)

    def warn(self, kind: str, message: str) -> bool:
        """Log ``message`` unless a warning of ``kind`` was logged less than a second ago; count it then.

        Returns whether it was logged.

        Under overload a warning per frame (each stale frame, each rejected one)
        took a third of the RTC's CPU in logging alone: a repeated warning costs a
        counter (``warnings_repeated`` in the status) and the status's ``message``.
        """
        return self._log_throttled(kind, message, "warning")

    def _log_throttled(self, kind: str, message: str, severity: str) -> bool:
        """:meth:`warn` at ``severity`` (info or warning)."""
        self.last_message = message
        now_s = time.monotonic()
        if now_s - self._warned_s.get(kind, -math.inf) < 1.0:
            self.warnings_repeated += 1
            return False
        self._warned_s[kind] = now_s
        if severity == "warning":
            self.get_logger().warning(message)
        else:
            self.get_logger().info(message)
        return True

    def stamp_like(self, source: dict) -> dict:
        """Header stamp of an output answering ``source``: its own in lockstep (simulated time), now in real time."""
        if self.timing == "lockstep":
            return {"stamp_sec": source["stamp_sec"], "stamp_nanosec": source["stamp_nanosec"]}
        return stamp_fields(time.time())

    def count_input(self, topic: str, counter: int) -> int:
        """Note message ``counter`` of input ``topic``; return how many counters it skipped (lost).

        Every loop message carries a consecutive counter (frame, command or DM
        state index): a jump is a message that never arrived. Duplicates and
        out-of-order messages skip nothing here; the node rejects them itself.
        """
        last = self._input_last.get(topic)
        self.inputs_lost.setdefault(topic, 0)
        if last is not None and counter <= last:
            return 0
        lost = 0 if last is None else counter - last - 1
        self.inputs_lost[topic] += lost
        self._input_last[topic] = counter
        return lost

    def status(self) -> LoopStatus:
        msg = LoopStatus()
        msg.header.stamp = stamp_from_seconds(time.time())
        msg.node_name = self.get_name()
        msg.state = self.state
        msg.frames_processed = self.frames_processed
        msg.frames_rejected = self.frames_rejected
        msg.frames_late = self.frames_late
        msg.frames_lost = self.frames_lost
        msg.last_frame_index = self.last_frame_index
        msg.processing_time_mean_s = self._busy_total_s / max(self.frames_processed, 1)
        msg.processing_time_max_s = self._busy_max_s
        msg.latency_last_s = self.latency_last_s
        msg.message = self.last_message
        msg.input_topics = list(self.inputs_lost)
        msg.inputs_lost = list(self.inputs_lost.values())
        msg.warnings_repeated = self.warnings_repeated
        return msg

    def publish_status(self) -> None:
        self._status_behind = False
        self._status_pub.publish(self.status())


_PROCESS_SCHEDULER: WallClockScheduler | None = None
_PROCESS_SCHEDULER_TIMES: FrameTimeLog | None = None


def process_scheduler(bus: intra.IntraProcessBus) -> WallClockScheduler:
    """The one real-time thread of the process's nodes; its actions run under ``bus.lock``."""
    global _PROCESS_SCHEDULER
    if _PROCESS_SCHEDULER is None:
        _PROCESS_SCHEDULER = WallClockScheduler(name="loop-rt", lock=bus.lock)
        if _PROCESS_SCHEDULER_TIMES is not None:
            _PROCESS_SCHEDULER.trace(_PROCESS_SCHEDULER_TIMES)
    return _PROCESS_SCHEDULER


def _trace_process_scheduler(times: FrameTimeLog) -> None:
    """Mark the real-time thread's actions in ``times`` (``WallClockScheduler.trace``), from now or its start."""
    global _PROCESS_SCHEDULER_TIMES
    _PROCESS_SCHEDULER_TIMES = times
    if _PROCESS_SCHEDULER is not None:
        _PROCESS_SCHEDULER.trace(times)


def _gc_marks(times: FrameTimeLog):
    """A ``gc.callbacks`` entry marking each collection's start and end (frame index = generation) in ``times``:
    the latency benchmark tells a collector's pause from the machine's stalls with them."""
    def mark(phase: str, info: dict) -> None:
        times.mark("gc_start" if phase == "start" else "gc_end", info["generation"], time.time())
    return mark


def make_executor(context=None):
    """The executor the nodes spin in.

    The C++-backed EventsExecutor held a 1 kHz four-process chain on two cores where
    the Python executors did not (measured in the project notes); it is experimental
    in Jazzy, so fall back to the single-threaded one if it is missing.
    """
    try:
        from rclpy.experimental import EventsExecutor
    except ImportError:
        return rclpy.executors.SingleThreadedExecutor(context=context)
    return EventsExecutor(context=context)


def run_node(node_class, args=None) -> int:
    """Process entry point of one node: see :func:`run_nodes`."""
    return run_nodes([node_class], args)


def run_nodes(node_classes, args=None) -> int:
    """Process entry point: init, build the nodes, spin until SIGINT/SIGTERM, clean up.

    Several nodes in one process (a composed deployment) share one context, hence
    one DDS participant, one executor and one real-time thread, like the nodes of
    a ROS 2 component container. The messages between them go by direct calls
    (:mod:`.intra`), in real time on the real-time thread, in lockstep one frame
    an executor task; one callback runs at a time.

    A :class:`ParameterError` at construction exits with status 2 and the message
    naming the parameter, before any topic is touched; so does a
    ``realtime_priority`` the process may not have (the process takes the highest
    of its nodes'). A clean stop ends the process (status 0) without returning.

    rclpy's own signal handling is off: the EventsExecutor spins in C++ and neither
    notices a context shut down by the handler nor survives ``shutdown()`` from
    another thread (both hang, measured). So Python handlers complete a stop
    future, which ends the spin: the handler runs at the next Python callback
    when the loop is busy, and an idle spin returns within its timeout to run it.
    The executor stays in C++ between events: spinning one event a call cost
    2.5 us more CPU an event (8.5 against 6.0 us a message in a ping-pong of raw
    messages in one process, measured), and a composed frame has five events.
    """
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    stop = Future()

    def request_stop(*_) -> None:
        if not stop.done():
            stop.set_result(True)

    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, request_stop)
    nodes = []

    def refuse(message: str) -> int:
        print(f"[FATAL] {message}", file=sys.stderr, flush=True)
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown()
        return 2

    bus = intra.install()
    for node_class in node_classes:
        try:
            nodes.append(node_class())
        except (ParameterError, ValueError) as exc:
            return refuse(str(exc))
    direct = bus.seal(direct=len(nodes) > 1)
    if direct:
        nodes[0].get_logger().info(f"delivered in the process, without DDS: {', '.join(direct)}")
    top = max(nodes, key=lambda node: node.realtime_priority)
    try:
        # After the nodes are built: DDS starts its threads with the participant (the
        # executor's, started later, inherit the priority).
        set_process_priority(top.realtime_priority)
    except PermissionError as exc:
        return refuse(str(ParameterError(top.get_name(), "realtime_priority", str(exc))))
    executor = make_executor()
    for node in nodes:
        executor.add_node(node)
    # The start-up objects (numpy, scipy, hcipy, the models: ~190 000 in the WFS) are
    # never freed: out of the collector's reach, a full collection no longer scans
    # them, which took 83 ms in the WFS (83 frames at 1 kHz, with the GIL held).
    gc.collect()
    gc.freeze()
    logged = next((node for node in nodes if node.times.enabled), None)
    if logged is not None:
        gc.callbacks.append(_gc_marks(logged.times))
        _trace_process_scheduler(logged.times)
    try:
        while not stop.done() and rclpy.ok():
            executor.spin_until_future_complete(stop, timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if _PROCESS_SCHEDULER is not None:
            _PROCESS_SCHEDULER.stop()
        for node in nodes:
            node.drain(executor)
        for node in nodes:
            node.state = "stopped"
            node.publish_status()
            node.times.save()
        # Delivery is asynchronous: give the final counters time to leave.
        time.sleep(0.2)
        for node in nodes:
            executor.remove_node(node)
            node.destroy_node()
        rclpy.try_shutdown()
    # Everything that must outlive the nodes (bag, time log, last status) is done:
    # skip the interpreter's final garbage collection, which took seconds in nodes
    # that had run a 1 kHz loop (seen in py-spy at exit) and got them killed at stop.
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(max(node.exit_status() for node in nodes))
