"""Loop events: frame gaps and node liveness as the recorder detects them (ROS-free).

An event says what a recorded run must be read with: frames of a topic missing
from the record (``FRAME_GAP``: lost on the way, or never sent, e.g. frames the
RTC skipped), a node whose 1 Hz LoopStatus heartbeat stopped (``NODE_SILENT``),
that announced its stop (``NODE_STOPPED``) or that is heard again, e.g.
restarted (``NODE_BACK``), and a bag that could not be written (``WRITE_FAILED``);
others publish ``NODE_DIED`` (the supervisor, when a process exits during the
run) and ``NODE_STATE`` (the RTC skipping every frame, or opening the loop). :class:`LoopEvent` mirrors
``eclips_msgs/msg/LoopEvent``; the recorder node publishes each event on
``/eclips/events`` and writes it into its bag. Times are wall-clock receive
times in ns, the time base of the bag.
"""
from __future__ import annotations

import enum
from dataclasses import asdict, dataclass


class EventKind(enum.IntEnum):
    """Values of ``LoopEvent.kind``: the constants of ``eclips_msgs/msg/LoopEvent``."""

    FRAME_GAP = 0
    NODE_SILENT = 1
    NODE_BACK = 2
    NODE_STOPPED = 3
    WRITE_FAILED = 4
    NODE_DIED = 5
    NODE_STATE = 6
    CONTROLLER_UPDATE = 7


#: LoopStatus ``state`` of a node that stops cleanly (eclips_common.node.run_node).
STOPPED_STATE = "stopped"


@dataclass(frozen=True)
class LoopEvent:
    """One event, field for field as ``eclips_msgs/msg/LoopEvent`` (``stamp_ns``: its header stamp)."""

    kind: EventKind
    stamp_ns: int
    reporter: str = ""
    node_name: str = ""
    topic: str = ""
    first_missing_frame: int = 0
    last_missing_frame: int = 0
    span_start_ns: int = 0
    span_end_ns: int = 0
    message: str = ""

    @property
    def missing_frames(self) -> int:
        """Frames a FRAME_GAP spans (0 for other kinds)."""
        if self.kind is not EventKind.FRAME_GAP:
            return 0
        return self.last_missing_frame - self.first_missing_frame + 1

    def as_dict(self) -> dict:
        """JSON-ready form; ``kind`` by name."""
        return dict(asdict(self), kind=self.kind.name)

    def to_msg(self, msg_class):
        """A ``LoopEvent`` message of the rclpy class ``msg_class``."""
        msg = msg_class()
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(self.stamp_ns), 10**9)
        for name, value in asdict(self).items():
            if name != "stamp_ns":
                setattr(msg, name, int(value) if name == "kind" else value)
        return msg

    @classmethod
    def from_msg(cls, msg) -> LoopEvent:
        """The event a ``LoopEvent`` message (rclpy or rosbags) carries.

        Raises
        ------
        ValueError
            If its ``kind`` is none of :class:`EventKind`.
        """
        return cls(kind=EventKind(msg.kind), stamp_ns=msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec,
                   reporter=msg.reporter, node_name=msg.node_name, topic=msg.topic,
                   first_missing_frame=int(msg.first_missing_frame), last_missing_frame=int(msg.last_missing_frame),
                   span_start_ns=int(msg.span_start_ns), span_end_ns=int(msg.span_end_ns), message=msg.message)


class FrameGaps:
    """Forward jumps of the frame counter of each topic, as FRAME_GAP events.

    A frame at or below the highest seen so far (a duplicate, out of order, or a
    restarted publisher counting from 0 again) leaves the reference where it is:
    the counter of a restarted node is not a gap until it passes its old value.
    """

    def __init__(self, reporter: str = ""):
        self.reporter = reporter
        self._last: dict[str, tuple[int, int]] = {}

    def frame(self, topic: str, frame_index: int, receive_ns: int, step: int = 1) -> LoopEvent | None:
        """Note frame ``frame_index`` of ``topic``; the gap it closes, if any.

        ``step`` is how far the counter moves from one message to the next (a
        topic its publisher decimates one in ``step``): a jump of more than
        ``step`` is a gap of ``jump // step - 1`` messages, and the event spans
        the frames from the first missing counter to the last.
        """
        last = self._last.get(topic)
        if last is None or frame_index > last[0]:
            self._last[topic] = (frame_index, receive_ns)
        if last is None or frame_index <= last[0] + step:
            return None
        first, end = last[0] + step, frame_index - step
        missing = "" if step == 1 else f", {(end - first) // step + 1} messages of one in {step}"
        return LoopEvent(EventKind.FRAME_GAP, receive_ns, reporter=self.reporter, topic=topic,
                         first_missing_frame=first, last_missing_frame=end,
                         span_start_ns=last[1], span_end_ns=receive_ns,
                         message=f"{topic}: frames {first}..{end} ({end - first + 1}{missing}) missing from the "
                                 f"record (lost on the way, or never sent: the RTC's frames_skipped counts those "
                                 f"it skipped)")


@dataclass
class _Heartbeat:
    last_ns: int
    state: str
    frames_processed: int
    silent: bool = False


class NodeLiveness:
    """Which nodes still send their LoopStatus heartbeat.

    Feed every status with :meth:`status` and call :meth:`check` periodically
    (a few times per ``silent_after_s``). A node unheard for longer than
    ``silent_after_s`` is reported once as NODE_SILENT; a node whose last status
    said it stopped is reported as NODE_STOPPED instead and never as silent; the
    next status of either is NODE_BACK (with "restarted" when its frame count
    went down). A node seen for the first time is no event.

    Parameters
    ----------
    silent_after_s : float
        Longest gap between two statuses of a live node [s] (they come at 1 Hz).
    reporter : str
        Name put into the events' ``reporter``.
    ignore : iterable of str
        Nodes not to watch (the reporter's own status).
    """

    def __init__(self, silent_after_s: float, reporter: str = "", ignore=()):
        if not silent_after_s > 0:
            raise ValueError(f"silent_after_s must be > 0, got {silent_after_s}")
        self.silent_after_ns = int(silent_after_s * 1e9)
        self.reporter = reporter
        self.ignore = frozenset(ignore)
        self.nodes: dict[str, _Heartbeat] = {}
        self._last_check_ns: int | None = None

    def status(self, node_name: str, state: str, frames_processed: int, receive_ns: int) -> LoopEvent | None:
        """Note one LoopStatus; the NODE_BACK or NODE_STOPPED event it makes, if any."""
        if node_name in self.ignore:
            return None
        beat = self.nodes.get(node_name)
        self.nodes[node_name] = _Heartbeat(receive_ns, state, frames_processed)
        if beat is None:
            return None
        common = dict(reporter=self.reporter, node_name=node_name, span_start_ns=beat.last_ns)
        if beat.silent or beat.state == STOPPED_STATE:
            silent_s = (receive_ns - beat.last_ns) / 1e9
            how = "silent" if beat.silent else "after its stop"
            restarted = (f", restarted (frames_processed {frames_processed} < {beat.frames_processed})"
                         if frames_processed < beat.frames_processed else "")
            return LoopEvent(EventKind.NODE_BACK, receive_ns, span_end_ns=receive_ns, **common,
                             message=f"{node_name}: status again after {silent_s:.1f} s {how}, "
                                     f"state {state}{restarted}")
        if state == STOPPED_STATE:
            return LoopEvent(EventKind.NODE_STOPPED, receive_ns, **common,
                             message=f"{node_name}: stopped after {frames_processed} frames")
        return None

    def check(self, now_ns: int) -> list[LoopEvent]:
        """NODE_SILENT events of the nodes unheard for longer than ``silent_after_s``.

        A check that comes itself more than half the threshold after the previous
        one means this process was stalled (CPU contention): statuses may be
        waiting in its queue, so it reports nothing this time.
        """
        previous, self._last_check_ns = self._last_check_ns, now_ns
        if previous is not None and now_ns - previous > self.silent_after_ns // 2:
            return []
        events = []
        for name, beat in self.nodes.items():
            if beat.silent or beat.state == STOPPED_STATE or now_ns - beat.last_ns <= self.silent_after_ns:
                continue
            beat.silent = True
            events.append(LoopEvent(EventKind.NODE_SILENT, now_ns, reporter=self.reporter, node_name=name,
                                    span_start_ns=beat.last_ns,
                                    message=f"{name}: no status for {(now_ns - beat.last_ns) / 1e9:.1f} s "
                                            f"(last state {beat.state}, {beat.frames_processed} frames)"))
        return events
