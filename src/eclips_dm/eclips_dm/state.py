"""The DM's state as it travels in the loop, and the OPD it stands for.

The DM publishes the modal command it applied (10 values), not its OPD map
(16384 values at 128 px): the WFS holds the same DM model and forms the OPD
itself. Only when an actuator hits its stroke is the state the clipped
actuator strokes (the mirror is then no longer a sum of fitted modes).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from eclips_disturbance.pupil import make_luvoir_a_pupil

from .dm import REFLECTION_FACTOR, DeformableMirror, ModalDm


def make_modal_dm(modes_m: np.ndarray, num_actuators_across: int, stroke_m: float = 1e-6) -> ModalDm:
    """The loop's DM on the LUVOIR-A pupil of the modes' grid, driven in those modes.

    The DM node and the WFS build it alike, so that the WFS turns a published
    state into the very OPD the DM took.
    """
    mirror = DeformableMirror(make_luvoir_a_pupil(modes_m.shape[-1]), num_actuators_across, stroke_m)
    return ModalDm(mirror, modes_m)


@dataclass(frozen=True)
class DmShape:
    """What the mirror took for one command.

    Attributes
    ----------
    modal_m : ndarray (K,)
        The modal command [m rms of OPD].
    actuators_m : ndarray (N*N,) or None
        Surface strokes after clipping, when ``clipped`` > 0; None otherwise.
    clipped : int
        Actuators held at a stroke limit.
    """

    modal_m: np.ndarray
    actuators_m: np.ndarray | None
    clipped: int


def shape_of_command(modal_dm: ModalDm, coefficients_m: np.ndarray) -> DmShape:
    """The shape a modal command gives the mirror, with the stroke limits."""
    actuators_m = modal_dm.actuators_m(coefficients_m)
    stroke_m = modal_dm.dm.stroke_m
    # Two reductions settle the usual case (nothing clipped) without the temporaries of counting.
    within = actuators_m.max(initial=-np.inf) <= stroke_m and actuators_m.min(initial=np.inf) >= -stroke_m
    clipped = 0 if within else int(np.count_nonzero(np.abs(actuators_m) > stroke_m))
    if clipped:
        modal_dm.dm.clip_count += clipped
        return DmShape(np.asarray(coefficients_m, dtype=float), np.clip(actuators_m, -stroke_m, stroke_m), clipped)
    return DmShape(np.asarray(coefficients_m, dtype=float), None, 0)


def opd_of_shape(modal_dm: ModalDm, modal_m: np.ndarray, actuators_m: np.ndarray | None = None) -> np.ndarray:
    """OPD map (n, n) of a DM state: the fitted modes' sum, or the clipped strokes' influence.

    Raises
    ------
    ValueError
        If the state does not match the model (number of modes or actuators).
    """
    if actuators_m is None or len(actuators_m) == 0:
        return modal_dm.opd_m(modal_m)
    dm = modal_dm.dm
    if len(actuators_m) != dm.num_actuators:
        raise ValueError(f"DM state has {len(actuators_m)} actuators, the DM model {dm.num_actuators}")
    n = dm.pupil.grid_size_px
    # The strokes are clipped already (by the DM that published them): no second clip.
    return REFLECTION_FACTOR * (dm.influence @ np.asarray(actuators_m, dtype=float)).reshape(n, n)
