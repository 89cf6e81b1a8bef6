"""Pseudo-open-loop (POL) telemetry of the RTC: what the WFS would have measured with a flat DM.

The sampled loop (``transfer.py``) measures ``M_k = phi_k - sum_j p_j C_{k-j}``,
``p`` the loop's discrete plant (1.5 frames of delay: ``p_2 = p_3 = 1/2``), ``phi_k``
the disturbance averaged over exposure k. The RTC knows its own commands, so

    POL_k = M_k + sum_{j>=1} p_j C_{k-j}

is the disturbance as its WFS saw it (plus the WFS noise): what a data-driven
controller is identified from, as CACAO's predictive control and modal gain
optimisation do. ``p_0 = 0`` for every delay, so POL_k needs no command computed
from frame k itself.

The time base is the RTC's processed frames, as the controllers' own history: a
frame the RTC skipped (stale) is neither in the controllers' history nor here,
and the DM held its command through it.
"""
from __future__ import annotations

import numpy as np

from .transfer import LoopModel


class PolTelemetry:
    """Ring buffers of the modal measurement, command and POL, one row per processed frame.

    Parameters
    ----------
    loop : LoopModel
        Rate and delay of the loop (its discrete plant reconstructs POL).
    num_modes : int
        Controlled modes K.
    capacity_frames : int
        Rows kept (the longest window a learner uses), >= the plant's length.
    """

    def __init__(self, loop: LoopModel, num_modes: int, capacity_frames: int):
        self.plant = loop.discrete_plant()
        if capacity_frames < self.plant.size:
            raise ValueError(f"capacity_frames must be >= {self.plant.size}, got {capacity_frames}")
        self.loop = loop
        self.num_modes = num_modes
        self.capacity_frames = int(capacity_frames)
        self._measurements = np.zeros((self.capacity_frames, num_modes))
        self._commands = np.zeros((self.capacity_frames, num_modes))
        self._pol = np.zeros((self.capacity_frames, num_modes))
        self._next = 0
        self.count = 0
        self._held_m = np.zeros(num_modes)

    def reset(self, held_command_m=None) -> None:
        """Forget every row: the loop restarts with the DM holding ``held_command_m`` (flat if None).

        Until the new rows reach back far enough, POL counts the held command
        as every earlier command, which is what the DM did.
        """
        self._next = 0
        self.count = 0
        self._held_m = (np.zeros(self.num_modes) if held_command_m is None
                        else np.array(held_command_m, dtype=float))

    def _row(self, frames_ago: int) -> int:
        return (self._next - 1 - frames_ago) % self.capacity_frames

    def add(self, measurement_m, command_m) -> np.ndarray:
        """Record frame k's measurement ``M_k`` and the command ``C_k`` computed from it; return ``POL_k`` (K,).

        Commands before the first recorded frame are the held one (:meth:`reset`; flat at start).
        """
        measurement_m = np.asarray(measurement_m, dtype=float)
        past = np.zeros(self.num_modes)
        for j in range(1, self.plant.size):
            if self.plant[j]:
                past += self.plant[j] * (self._commands[self._row(j - 1)] if j <= self.count else self._held_m)
        pol_m = measurement_m + past
        row = self._next
        self._measurements[row] = measurement_m
        self._commands[row] = command_m
        self._pol[row] = pol_m
        self._next = (row + 1) % self.capacity_frames
        self.count += 1
        return pol_m

    def _last(self, buffer: np.ndarray, frames: int | None) -> np.ndarray:
        n = min(self.count, self.capacity_frames) if frames is None else min(frames, self.count,
                                                                              self.capacity_frames)
        rows = (self._next - n + np.arange(n)) % self.capacity_frames
        return buffer[rows].copy()

    def pol_m(self, frames: int | None = None) -> np.ndarray:
        """The last ``frames`` POL rows (all kept if None), oldest first, shape (N, K)."""
        return self._last(self._pol, frames)

    def measurements_m(self, frames: int | None = None) -> np.ndarray:
        """The last measurements, oldest first, shape (N, K)."""
        return self._last(self._measurements, frames)

    def commands_m(self, frames: int | None = None) -> np.ndarray:
        """The last commands, oldest first, shape (N, K)."""
        return self._last(self._commands, frames)
