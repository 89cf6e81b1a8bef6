"""Per-frame event times of a node, kept in memory and written when it stops.

The latency benchmark needs, for every frame and every hop, when a message was
received and when the answer left: that is one float per event, so it is kept
in the node (no extra topic, no load on the transport being measured) and
written as one ``.npz`` when the node stops, as real-time controllers keep
their timing telemetry in memory buffers.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np


class FrameTimeLog:
    """Wall-clock times of named events, each tagged with a frame index.

    Parameters
    ----------
    path : str
        Where :meth:`save` writes; ``""`` disables the log (``mark`` does nothing).
    """

    def __init__(self, path: str = ""):
        self.path = path
        self._events: dict[str, tuple[list, list]] = {}

    @property
    def enabled(self) -> bool:
        return bool(self.path)

    def mark(self, event: str, frame_index: int, time_s: float) -> None:
        if not self.path:
            return
        frames, times = self._events.setdefault(event, ([], []))
        frames.append(frame_index)
        times.append(time_s)

    def arrays(self) -> dict[str, np.ndarray]:
        """``{event}_frame`` (int64) and ``{event}_s`` (float64) arrays for every event."""
        out = {}
        for event, (frames, times) in self._events.items():
            out[f"{event}_frame"] = np.asarray(frames, dtype=np.int64)
            out[f"{event}_s"] = np.asarray(times, dtype=np.float64)
        return out

    def save(self) -> Path | None:
        """Write the log atomically (temporary file, then rename); None when disabled."""
        if not self.path:
            return None
        path = Path(self.path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".partial.npz")
        np.savez(tmp, **self.arrays())
        os.replace(tmp, path)
        return path


def load_time_log(path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``{event: (frame_index, time_s)}`` of a log written by :meth:`FrameTimeLog.save`."""
    with np.load(Path(path)) as data:
        events = {key[:-len("_frame")] for key in data.files if key.endswith("_frame")}
        return {event: (data[f"{event}_frame"], data[f"{event}_s"]) for event in events}
