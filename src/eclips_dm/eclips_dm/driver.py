"""The DM node's mirror and when each command takes effect (the shape: eclips_dm.state)."""
from __future__ import annotations

from .dm import ModalDm


class DmDriver:
    """A modal DM and its pure delay: each command applies ``delay_frames`` after its exposure.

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

    @property
    def num_modes(self) -> int:
        return self.modal_dm.num_modes

    def apply_time_s(self, exposure_end_s: float) -> float:
        """When a command answering an exposure that ended at ``exposure_end_s`` is applied."""
        return exposure_end_s + self.delay_s
