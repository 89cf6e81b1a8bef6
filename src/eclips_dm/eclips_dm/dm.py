"""A 64x64-actuator deformable mirror in the LUVOIR-A pupil.

Influence functions are Gaussians, ``exp(-r^2 / (2 w^2))`` with ``w`` set so a
neighbour one pitch away sees ``crosstalk`` (0.15 by default, as HCIPy's
``make_gaussian_influence_functions``), truncated at ``truncation_pitch``
pitches and stored as one sparse matrix (pixels x actuators). The 64
actuators span the 15 m grid (pitch 0.234 m, two pixels of the 128 px grid).

Conventions
-----------
* Actuator commands and ``surface_m`` are mirror surface heights.
* The DM is reflective: the OPD it adds is ``opd_m = 2 * surface_m``.
* Commands beyond +/- ``stroke_m`` (surface) are clipped, and counted.
* A modal command (coefficients of OPD modes, m rms) becomes actuator surface
  commands by least squares over the pupil mask (with a small Tikhonov term
  for actuators the pupil barely sees); the OPD of the fitted modes is
  precomputed, so a modal command's OPD is ``sum c_i fitted_opd_i``.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from eclips_disturbance.pupil import Pupil, make_luvoir_a_pupil

REFLECTION_FACTOR = 2.0


@lru_cache(maxsize=4)
def _influence_matrix(grid_size_px: int, diameter_m: float, num_actuators_across: int,
                      crosstalk: float, truncation_pitch: float) -> sp.csc_matrix:
    """Sparse (n*n, N*N) Gaussian influence functions, cached (they take ~0.1 s)."""
    pitch_m = diameter_m / num_actuators_across
    width_m = pitch_m / np.sqrt(-2 * np.log(crosstalk))
    pix_m = diameter_m / grid_size_px
    pix_c = (np.arange(grid_size_px) - (grid_size_px - 1) / 2) * pix_m
    act_c = (np.arange(num_actuators_across) - (num_actuators_across - 1) / 2) * pitch_m
    # Separable Gaussian: 1-D weights per axis, kept within the truncation radius.
    d = pix_c[:, None] - act_c[None, :]
    g1 = np.exp(-d ** 2 / (2 * width_m ** 2))
    g1[np.abs(d) > truncation_pitch * pitch_m] = 0
    g1 = sp.csr_matrix(g1)
    # Pixel index = row * n + col (y then x); actuator index = ay * N + ax.
    return sp.kron(g1, g1, format="csc")


@dataclass
class DeformableMirror:
    """Gaussian-influence DM over a pupil.

    Parameters
    ----------
    pupil : Pupil
        Grid the surface is sampled on (default the 128 px LUVOIR-A pupil).
    num_actuators_across : int
        Actuators across the grid side (64 for LUVOIR-A).
    stroke_m : float
        Surface stroke limit; commands are clipped to [-stroke_m, stroke_m].
    crosstalk : float
        Influence at one pitch.
    truncation_pitch : float
        Influence functions are zero beyond this many pitches (per axis).
    """

    pupil: Pupil | None = None
    num_actuators_across: int = 64
    stroke_m: float = 1e-6
    crosstalk: float = 0.15
    truncation_pitch: float = 3.0

    def __post_init__(self):
        if self.pupil is None:
            self.pupil = make_luvoir_a_pupil()
        if self.num_actuators_across < 2:
            raise ValueError(f"num_actuators_across must be >= 2, got {self.num_actuators_across}")
        if not self.stroke_m > 0:
            raise ValueError(f"stroke_m must be > 0, got {self.stroke_m}")
        if not 0 < self.crosstalk < 1:
            raise ValueError(f"crosstalk must be in (0, 1), got {self.crosstalk}")
        self.influence = _influence_matrix(self.pupil.grid_size_px, self.pupil.diameter_m,
                                           self.num_actuators_across, self.crosstalk,
                                           self.truncation_pitch)
        self.clip_count = 0

    @property
    def num_actuators(self) -> int:
        return self.num_actuators_across ** 2

    def clip(self, actuator_m) -> np.ndarray:
        """Clip commands to the stroke and add the number clipped to ``clip_count``."""
        a = np.asarray(actuator_m, dtype=float).reshape(-1)
        if a.shape != (self.num_actuators,):
            raise ValueError(f"actuator_m must have {self.num_actuators} values, got {a.size}")
        over = np.abs(a) > self.stroke_m
        self.clip_count += int(over.sum())
        return np.clip(a, -self.stroke_m, self.stroke_m) if over.any() else a

    def surface_m(self, actuator_m) -> np.ndarray:
        """Mirror surface (n, n) for surface commands (N*N,), after clipping."""
        n = self.pupil.grid_size_px
        return (self.influence @ self.clip(actuator_m)).reshape(n, n)

    def opd_m(self, actuator_m) -> np.ndarray:
        """OPD added by the DM, 2 x surface (reflection), (n, n)."""
        return REFLECTION_FACTOR * self.surface_m(actuator_m)


class ModalDm:
    """A DM driven in a modal basis: least-squares fit and precomputed fitted OPDs.

    Parameters
    ----------
    dm : DeformableMirror
    modes_m : ndarray, shape (K, n, n)
        Control modes as OPD (1 m rms over the pupil mask).
    regularization : float
        Tikhonov weight relative to the mean diagonal of ``A^T A``; it only
        pins down actuators that see almost no pupil.
    """

    def __init__(self, dm: DeformableMirror, modes_m, regularization: float = 1e-3):
        modes_m = np.asarray(modes_m, dtype=float)
        n = dm.pupil.grid_size_px
        if modes_m.ndim != 3 or modes_m.shape[1:] != (n, n):
            raise ValueError(f"modes_m must be (K, {n}, {n}), got shape {modes_m.shape}")
        if regularization < 0:
            raise ValueError(f"regularization must be >= 0, got {regularization}")
        self.dm = dm
        mask = dm.pupil.mask.ravel()
        a = dm.influence[mask]
        normal = (a.T @ a).tocsc()
        normal = normal + regularization * normal.diagonal().mean() * sp.identity(
            normal.shape[0], format="csc")
        solve = spla.factorized(normal)
        targets = modes_m.reshape(len(modes_m), -1)[:, mask] / REFLECTION_FACTOR
        rhs = (a.T @ targets.T)
        #: Surface commands per 1 m rms of each mode, (N*N, K).
        self.mode_to_actuator_m = np.column_stack([solve(rhs[:, k]) for k in range(len(modes_m))])
        #: OPD of each fitted mode, (K, n, n): the DM OPD of a modal command is sum c_i * this.
        # C order: a command's OPD is then one pass over contiguous mode maps (the
        # transposed product read them with a stride, at half the speed).
        self.fitted_opd_m = np.ascontiguousarray(
            REFLECTION_FACTOR * (dm.influence @ self.mode_to_actuator_m).T.reshape(len(modes_m), n, n))
        residual = (modes_m - self.fitted_opd_m).reshape(len(modes_m), -1)[:, mask]
        #: Fitting error, rms over the mask per 1 m rms of each mode (fraction).
        self.fitting_error_fraction = np.sqrt(np.mean(residual ** 2, axis=1))

    @property
    def num_modes(self) -> int:
        return self.fitted_opd_m.shape[0]

    def actuators_m(self, coefficients_m) -> np.ndarray:
        """Surface commands (N*N,) for modal coefficients (K,) [m rms of OPD]."""
        c = self._check(coefficients_m)
        return self.mode_to_actuator_m @ c

    def opd_m(self, coefficients_m) -> np.ndarray:
        """DM OPD (n, n) of a modal command: sum c_i fitted_opd_i (no stroke clipping)."""
        c = self._check(coefficients_m)
        k, n, _ = self.fitted_opd_m.shape
        return (c @ self.fitted_opd_m.reshape(k, n * n)).reshape(n, n)

    def fitting_error_m(self, amplitude_m) -> np.ndarray:
        """Fitting error rms [m] of each mode applied with ``amplitude_m`` rms (scalar or (K,))."""
        return self.fitting_error_fraction * np.asarray(amplitude_m, dtype=float)

    def _check(self, coefficients_m) -> np.ndarray:
        c = np.asarray(coefficients_m, dtype=float)
        if c.shape != (self.num_modes,):
            raise ValueError(f"coefficients_m must be ({self.num_modes},), got shape {c.shape}")
        return c
