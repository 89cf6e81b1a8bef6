"""Modal commands to DM OPD, with the stroke limits, and when each takes effect."""
from __future__ import annotations

import numpy as np

from .dm import ModalDm


class DmDriver:
    """Turns modal commands into the OPD the mirror really takes.

    Within the stroke the OPD is the sum of the precomputed fitted modes (exact
    for the linear mirror and fast); when an actuator would pass a stroke limit
    the clipped actuator commands are applied through the influence functions.

    Parameters
    ----------
    modal_dm : ModalDm
    delay_frames : float
        Pure delay from the end of the answered exposure to the application.
    period_s : float
        Loop frame period.
    """

    def __init__(self, modal_dm: ModalDm, delay_frames: float, period_s: float):
        self.modal_dm = modal_dm
        self.delay_s = delay_frames * period_s
        self.stroke_m = modal_dm.dm.stroke_m

    @property
    def num_modes(self) -> int:
        return self.modal_dm.num_modes

    def apply_time_s(self, exposure_end_s: float) -> float:
        """When a command answering an exposure that ended at ``exposure_end_s`` is applied."""
        return exposure_end_s + self.delay_s

    def opd_m(self, coefficients_m: np.ndarray) -> tuple[np.ndarray, int]:
        """DM OPD (n, n) of a modal command, and the number of actuators clipped."""
        actuators_m = self.modal_dm.actuators_m(coefficients_m)
        # Two reductions settle the usual case (nothing clipped) without the
        # temporaries of counting.
        stroke_m = self.stroke_m
        if actuators_m.max(initial=-np.inf) > stroke_m or actuators_m.min(initial=np.inf) < -stroke_m:
            clipped = int(np.count_nonzero(np.abs(actuators_m) > stroke_m))
            return self.modal_dm.dm.opd_m(actuators_m), clipped
        return self.modal_dm.opd_m(coefficients_m), 0
