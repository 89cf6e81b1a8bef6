"""The real-time controller core: WFS image -> modal estimate -> per-mode control.

Modes whose controller has all ``a`` coefficients zero are left uncontrolled:
their command stays 0 (the paper's gain of 0 where correction does not help),
and their recursive coefficients are dropped so that the open-loop mode is not
mistaken for a marginally stable integrator.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from eclips_wfs.calibration import Calibration

from .controllers import ArmaBank
from .transfer import LoopModel

CONTROLLER_KINDS = ("integrator", "predictive")


@dataclass(frozen=True)
class ControllerSet:
    """Per-mode controller coefficients, as the analytic optimiser writes them.

    Attributes
    ----------
    kind : {"integrator", "predictive"}
    a : ndarray (K, q+1)
        Measurement coefficients (``transfer.py`` convention).
    b : ndarray (K, p)
        Recursive coefficients.
    basis_id : str
        Control basis the coefficients were optimised for.
    rate_hz, delay_frames : float
        Loop they were optimised for.
    magnitude_v : float
        Guide star magnitude assumed by the optimisation (informative).
    """

    kind: str
    a: np.ndarray
    b: np.ndarray
    basis_id: str
    rate_hz: float
    delay_frames: float
    magnitude_v: float = float("nan")

    def __post_init__(self):
        if self.kind not in CONTROLLER_KINDS:
            raise ValueError(f"controller kind must be one of {CONTROLLER_KINDS}, got {self.kind!r}")

    @property
    def num_modes(self) -> int:
        return self.a.shape[0]

    @classmethod
    def integrators(cls, gains, basis_id: str, rate_hz: float, delay_frames: float,
                    magnitude_v: float = float("nan")) -> "ControllerSet":
        g = np.asarray(gains, dtype=float)
        return cls("integrator", g[:, None], np.ones((g.size, 1)), basis_id, rate_hz,
                   delay_frames, magnitude_v)

    def bank(self, loop: LoopModel) -> ArmaBank:
        """Controllers for ``loop``, checked for closed-loop stability mode by mode.

        Raises
        ------
        ValueError
            If the loop differs from the one optimised for, or a mode is unstable.
        """
        if not np.isclose(loop.rate_hz, self.rate_hz) or not np.isclose(loop.delay_frames, self.delay_frames):
            raise ValueError(f"controllers were optimised for {self.rate_hz} Hz, {self.delay_frames} "
                             f"frames delay; the loop runs {loop.rate_hz} Hz, {loop.delay_frames} frames")
        b = np.where(np.all(self.a == 0, axis=1)[:, None], 0.0, self.b)
        return ArmaBank(self.a, b, loop=loop)

    def save(self, path) -> Path:
        path = Path(path)
        np.savez(path, kind=self.kind, a=self.a, b=self.b, basis_id=self.basis_id,
                 rate_hz=self.rate_hz, delay_frames=self.delay_frames, magnitude_v=self.magnitude_v)
        return path

    @classmethod
    def load(cls, path) -> "ControllerSet":
        with np.load(path) as d:  # a path or a file object (a bag's attachment)
            return cls(kind=str(d["kind"]), a=d["a"], b=d["b"], basis_id=str(d["basis_id"]),
                       rate_hz=float(d["rate_hz"]), delay_frames=float(d["delay_frames"]),
                       magnitude_v=float(d["magnitude_v"]))


class ModalRtc:
    """Reconstruction and control of the first K calibrated modes.

    Parameters
    ----------
    calibration : Calibration
        Interaction matrix and reconstructor of the WFS; all its modes are
        estimated (a fuller least-squares fit estimates each mode better).
    controllers : ArmaBank
        One controller per controlled mode, K <= calibration.num_modes.
    loop : LoopModel
        Rate and delay the controllers run at (their closed loops echo the WFS noise).
    """

    def __init__(self, calibration: Calibration, controllers: ArmaBank, loop: LoopModel):
        if controllers.num_modes > calibration.num_modes:
            raise ValueError(f"{controllers.num_modes} controllers for a calibration of "
                             f"{calibration.num_modes} modes")
        self.calibration = calibration
        self.loop = loop
        self._set_controllers(controllers)

    def _set_controllers(self, controllers: ArmaBank) -> None:
        # Read every frame (divergence detector): once per set of controllers (a bank checked for this
        # loop brings them), and before anything is replaced, so that a refusal leaves the controllers
        # in use whole.
        noise_gain = controllers.noise_gains_in(self.loop)
        controlled = np.any(controllers.a != 0, axis=1)
        controlled.flags.writeable = False
        self.controllers, self._controlled, self._noise_gain = controllers, controlled, noise_gain

    @property
    def num_modes(self) -> int:
        return self.controllers.num_modes

    @property
    def controlled(self) -> np.ndarray:
        """(K,) bool, read-only: modes with a controller (any ``a`` nonzero); the others stay open."""
        return self._controlled

    def estimate(self, image_e: np.ndarray) -> np.ndarray:
        """Modal estimate (Kcal,) [m rms] of the residual seen in one WFS image.

        Raises
        ------
        ValueError
            If the image has the wrong shape or no flux, or the estimate of one of
            the K modes is not finite.
        """
        estimate_m = self.calibration.reconstruct(image_e)
        bad = np.nonzero(~np.isfinite(estimate_m[:self.num_modes]))[0]
        if bad.size:
            raise ValueError(f"estimate has non-finite values at modes {bad.tolist()}")
        return estimate_m

    def measured_noise_var_m2(self, image_e: np.ndarray, read_noise_e: float) -> np.ndarray:
        """Variance (K,) [m^2] the WFS noise of ``image_e``'s flux puts in each mode's measured residual.

        The estimate's photon and read noise (``Calibration.noise_variance_m2``) times
        each mode's closed-loop echo of it (``transfer.measurement_noise_gain``): what a
        stable loop measures from noise alone.
        """
        return self.calibration.noise_variance_m2(image_e, read_noise_e)[:self.num_modes] * self._noise_gain

    def control(self, estimate_m: np.ndarray) -> np.ndarray:
        """Command (K,) [m rms] from the estimate of one frame (controller state advances)."""
        return self.controllers.update(estimate_m[:self.num_modes])

    def reset(self) -> None:
        self.controllers.reset()

    def swap_controllers(self, controllers: ArmaBank, pol_m) -> None:
        """Replace the controllers between two frames, continuing from the past they would have made
        on the loop's pseudo-open-loop ``pol_m`` (N, K), oldest first (``ArmaBank.load_pol_history``).

        Raises
        ------
        ValueError
            For another number of modes, a bad ``pol_m`` or a closed loop that is not stable;
            the controllers in use then stay.
        """
        if controllers.num_modes != self.num_modes:
            raise ValueError(f"{controllers.num_modes} controllers to replace {self.num_modes}")
        controllers.load_pol_history(pol_m, self.loop.discrete_plant())
        self._set_controllers(controllers)

    def restart_from(self, command_m: np.ndarray) -> None:
        """Resume control of a DM holding ``command_m`` (K,) (``ArmaBank.restart_from``)."""
        self.controllers.restart_from(command_m)
