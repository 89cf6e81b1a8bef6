"""What the WFS sees in one exposure: telescope OPD minus the time-averaged DM.

The DM may change shape during an exposure (with 1.5 frames of delay it always
does, half way through). The residual of an exposure is the telescope OPD
averaged over the exposure (the telescope node's boxcar) minus the DM OPD
averaged over the same window, each DM state weighted by the time it was held.
The ZWFS image is then formed from that mean residual: at the picometre
residuals of this loop the sensor is linear to 1e-4, so the image of the mean
equals the mean image to that order.
"""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np

from .detector import ZwfsDetector


class _TimedStates:
    """States and the time each was applied; the weight of each over a window (the time it was held)."""

    def __init__(self, initial_state):
        self._times_s = [-math.inf]
        self._states = [initial_state]

    def _append(self, applied_time_s: float, state) -> None:
        if applied_time_s < self._times_s[-1]:
            raise ValueError(f"DM state applied at {applied_time_s} s arrived after one applied "
                             f"at {self._times_s[-1]} s (out of order)")
        self._times_s.append(applied_time_s)
        self._states.append(state)

    def _held(self, start_s: float, end_s: float) -> list:
        """(state, weight) of each state held during ``[start_s, end_s)``, the weights summing to 1."""
        if not end_s > start_s:
            raise ValueError(f"window [{start_s}, {end_s}) is empty")
        times = self._times_s + [math.inf]
        held = [(state, min(times[i + 1], end_s) - max(times[i], start_s))
                for i, state in enumerate(self._states)]
        return [(state, held_s / (end_s - start_s)) for state, held_s in held if held_s > 0]

    def discard_before(self, time_s: float) -> None:
        """Forget states replaced before ``time_s`` (keeps the one held at ``time_s``)."""
        # bisect, not np.searchsorted: that converts the whole list to an array each call.
        keep = max(0, bisect.bisect_right(self._times_s, time_s) - 1)
        del self._times_s[:keep], self._states[:keep]

    def __len__(self) -> int:
        return len(self._states)


class DmHistory(_TimedStates):
    """DM OPD states (or any arrays of one shape) and the time each was applied.

    Parameters
    ----------
    initial_opd_m : ndarray (n, n)
        Shape held before the first applied command (a flat DM: zeros).
    """

    def __init__(self, initial_opd_m: np.ndarray):
        super().__init__(np.asarray(initial_opd_m, dtype=float))
        self._scratch = np.empty_like(self._states[0])

    def add(self, applied_time_s: float, opd_m: np.ndarray) -> None:
        """Record that the DM took the shape ``opd_m`` at ``applied_time_s``.

        Raises
        ------
        ValueError
            If the time is earlier than the last state's or the shape differs.
        """
        if opd_m.shape != self._states[0].shape:
            raise ValueError(f"DM OPD shape {opd_m.shape} differs from {self._states[0].shape}")
        self._append(applied_time_s, opd_m)

    def mean_opd_m(self, start_s: float, end_s: float) -> np.ndarray:
        """Time-weighted mean DM OPD over ``[start_s, end_s)``."""
        weighted = self._held(start_s, end_s)
        mean = np.zeros_like(self._states[0]) if not weighted else np.empty_like(self._states[0])
        # The first weighted state starts the sum (what 0 + w s gives), the others go
        # through one preallocated buffer instead of a new temporary each.
        for j, (state, weight) in enumerate(weighted):
            if j == 0:
                np.multiply(state, weight, out=mean)
            else:
                mean += np.multiply(state, weight, out=self._scratch)
        return mean


class ModalDmHistory(_TimedStates):
    """A modal DM's states and the time each was applied, as commands: an exposure's mean OPD is one map.

    The OPD is linear in the modal command, so the time-weighted mean of the
    states' maps is the map of their mean command: one (modes x pixels) product
    an exposure, instead of one a state and the weighted sum of the maps. A
    state whose strokes were clipped is no modal command: its map is kept and
    added with its weight.

    Parameters
    ----------
    modal_dm : ModalDm
        The DM's model (``eclips_dm.dm.ModalDm``); a flat DM is held before the first state.
    """

    def __init__(self, modal_dm):
        self._opd_of_command_m = modal_dm.opd_m
        self.num_modes = modal_dm.num_modes
        self.shape = modal_dm.fitted_opd_m.shape[1:]
        super().__init__((np.zeros(self.num_modes), None))

    def add(self, applied_time_s: float, modal_m: np.ndarray, clipped_opd_m: np.ndarray | None = None) -> None:
        """Record the DM's state from ``applied_time_s``: its modal command, and its map if clipped.

        Raises
        ------
        ValueError
            If the time is earlier than the last state's, or a size differs from the model's.
        """
        if modal_m.shape != (self.num_modes,):
            raise ValueError(f"DM command of shape {modal_m.shape}, the DM model has {self.num_modes} modes")
        if clipped_opd_m is not None and clipped_opd_m.shape != self.shape:
            raise ValueError(f"DM OPD shape {clipped_opd_m.shape} differs from {self.shape}")
        self._append(applied_time_s, (modal_m, clipped_opd_m))

    def mean_opd_m(self, start_s: float, end_s: float) -> np.ndarray:
        """Time-weighted mean DM OPD (n, n) over ``[start_s, end_s)``, a new array."""
        weighted = self._held(start_s, end_s)
        command_m = sum((weight * modal_m for (modal_m, opd_m), weight in weighted if opd_m is None),
                        np.zeros(self.num_modes))
        mean = self._opd_of_command_m(command_m)
        for (_, opd_m), weight in weighted:
            if opd_m is not None:
                mean += weight * opd_m
        return mean


class DmTruth:
    """The ground truth of a DM state: its OPD's projection on the basis (remove_mean off).

    The truth of the residual is the telescope's projection minus the DM's. The DM's is
    linear in its modal command (basis coefficients per mode, (K, num_modes)), and its
    exposure mean weights the states as the OPD's does: a history of projections beside
    the history of maps costs 40 x 10 a state instead of 40 x 11k a frame.

    Parameters
    ----------
    basis : PcaBasis
    fitted_opd_m : ndarray (num_modes, n, n)
        OPD of each DM mode as the mirror fits it (``ModalDm.fitted_opd_m``).
    """

    def __init__(self, basis, fitted_opd_m: np.ndarray):
        self.basis = basis
        self.modal_truth_m = basis.project(fitted_opd_m, remove_mean=False).T

    def of_state(self, modal_m: np.ndarray, actuators_m: np.ndarray | None,
                 opd_m: np.ndarray | None) -> np.ndarray:
        """Projection (K,) of a state of OPD ``opd_m``; clipped strokes (``actuators_m`` not empty)
        break the linearity, and the map is projected then (``opd_m`` is needed only then)."""
        if actuators_m is None or len(actuators_m) == 0:
            return self.modal_truth_m @ modal_m
        return self.basis.project(opd_m, remove_mean=False)


def last_command_affecting(frame_index: int, delay_frames: float) -> int:
    """Index of the last WFS frame whose command lands inside exposure ``frame_index``.

    Frame k exposes over [k, k + 1) T; the command answering frame j is applied
    at (j + 1 + delay_frames) T. It matters to exposure k when that is before
    (k + 1) T, i.e. j < k - delay_frames. Returns -1 when none does.
    """
    return max(math.ceil(frame_index - delay_frames - 1e-9) - 1, -1)


@dataclass
class WfsFrameResult:
    image_e: np.ndarray
    residual_opd_m: np.ndarray


@dataclass
class ExposureModel:
    """Residual formation and detection for each exposure.

    Parameters
    ----------
    detector : ZwfsDetector
    magnitude_v : float
    exposure_s : float
    seed : int
        Frame k's photon and read noise come from ``default_rng([seed, k])``: a
        frame's noise does not depend on what was computed before it, so runs are
        reproducible whatever the order frames are processed in.
    dm : DmHistory or ModalDmHistory, optional
        The DM's states over time (`ModalDmHistory` for a modal DM); a flat DM
        if not given.
    """

    detector: ZwfsDetector
    magnitude_v: float
    exposure_s: float
    seed: int = 0
    dm: DmHistory | ModalDmHistory | None = None

    def __post_init__(self):
        if self.dm is None:
            n = self.detector.model.grid_size_px
            self.dm = DmHistory(np.zeros((n, n)))

    def expose(self, frame_index: int, telescope_opd_m: np.ndarray,
               start_s: float, end_s: float) -> WfsFrameResult:
        """Image of frame ``frame_index`` whose mean telescope OPD over [start_s, end_s) is given."""
        # The mean is a fresh array of this frame: the residual takes its place.
        residual_opd_m = self.dm.mean_opd_m(start_s, end_s)
        np.subtract(telescope_opd_m, residual_opd_m, out=residual_opd_m)
        rng = np.random.default_rng([self.seed, frame_index])
        image_e = self.detector.image_e(residual_opd_m, self.magnitude_v, self.exposure_s, rng)
        return WfsFrameResult(image_e=image_e, residual_opd_m=residual_opd_m)
