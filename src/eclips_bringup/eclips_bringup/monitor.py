"""Collects the LoopStatus telemetry of a running loop, for the run summary."""
from __future__ import annotations

import threading
import time

import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node

from eclips_common.qos import STATUS_QOS, TOPIC_STATUS
from eclips_msgs.msg import LoopStatus


class StatusMonitor:
    """Latest LoopStatus per node, gathered by a background executor on its own context."""

    def __init__(self, env_domain_id: int):
        self.context = Context()
        rclpy.init(context=self.context, domain_id=env_domain_id)
        self.node = Node("eclips_monitor", context=self.context)
        self.latest: dict[str, LoopStatus] = {}
        self._dm_progress = (-1, time.monotonic())
        self.node.create_subscription(LoopStatus, TOPIC_STATUS, self._on_status, STATUS_QOS)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self.executor.spin, daemon=True)
        self._thread.start()

    def _on_status(self, msg: LoopStatus) -> None:
        self.latest[msg.node_name] = msg

    def close(self) -> None:
        self.executor.shutdown()
        self._thread.join(5)
        self.node.destroy_node()
        self.context.try_shutdown()

    def finished(self, settle_s: float = 3.0) -> bool:
        """The telescope has published its last frame and the DM has answered it.

        Also true when the DM has made no progress for ``settle_s`` after the
        telescope finished: frames lost on the way must not keep the run alive.
        """
        telescope, dm = self.latest.get("telescope"), self.latest.get("dm")
        if telescope is None or dm is None or telescope.state != "finished":
            return False
        now_s = time.monotonic()
        # The DM's last answered frame, not its command count: safe-state commands
        # (the loop opened while the WFS was silent) answer no new frame.
        if dm.last_frame_index != self._dm_progress[0]:
            self._dm_progress = (dm.last_frame_index, now_s)
        answered_all = dm.frames_processed > 0 and dm.last_frame_index + 1 >= telescope.frames_processed
        return answered_all or now_s - self._dm_progress[1] > settle_s

    def summary(self) -> str:
        """A table of the frame accounting of every node seen."""
        lines = [f"{'node':<12}{'state':<12}{'processed':>10}{'rejected':>10}{'late':>8}{'lost':>8}"
                 f"{'mean ms':>10}{'max ms':>10}"]
        for name in sorted(self.latest):
            s = self.latest[name]
            lines.append(f"{name:<12}{s.state:<12}{s.frames_processed:>10}{s.frames_rejected:>10}"
                         f"{s.frames_late:>8}{s.frames_lost:>8}{s.processing_time_mean_s * 1e3:>10.3f}"
                         f"{s.processing_time_max_s * 1e3:>10.3f}")
        return "\n".join(lines)
