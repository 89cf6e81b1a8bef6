"""Zernike wavefront sensor (ZWFS) models on the pupil grid.

Two models of the same sensor, both returning the pupil-plane intensity
normalized so that without the dot it would be ``P^2`` (the pupil
transmission), one value per pupil-grid pixel:

* :class:`FourierZwfs`, the full model: the field ``E = P exp(i phi)`` goes to
  a focal plane where a dot of diameter ``dot_diameter_lod`` (lambda/D, D the
  15 m circumscribed diameter) shifts the phase by ``phase_step_rad``, and back:
  ``E_out = E + (exp(i theta) - 1) FT^-1[M FT(E)]`` (HCIPy's
  ``ZernikeWavefrontSensorOptics``). For calibration and checks.
* :class:`FastZwfs`, the per-pixel model of N'Diaye et al. (2013), for the
  real-time path:
  ``I = P^2 + 2 b^2 (1 - cos th) + 2 P b [sin phi sin th - cos phi (1 - cos th)]``
  with ``b = FT^-1[M FT(P)]`` precomputed from the pupil (real, since P is real
  and the dot centro-symmetric). The sine and cosine of the phase are kept (the
  non-linear terms); what it neglects is the change of ``b`` with the
  aberration, which is the light of the aberration that falls in the dot.

Both are monochromatic: the sensor is modelled at one wavelength, the band
centre 545 nm by default, the monochromatic equivalent of the 20 % WFS band
(the photon budget still counts the whole band). Phase is
``phi = 2 pi opd_m / wavelength_m``.
"""
from __future__ import annotations

import hcipy
import numpy as np

from eclips_disturbance.pupil import Pupil, make_luvoir_a_pupil

DEFAULT_WAVELENGTH_M = 545e-9
DEFAULT_DOT_DIAMETER_LOD = 1.06
DEFAULT_PHASE_STEP_RAD = np.pi / 2


def _check_opd(opd_m, n: int) -> np.ndarray:
    opd = np.asarray(opd_m, dtype=float)
    if opd.shape != (n, n):
        raise ValueError(f"opd_m must have shape ({n}, {n}), got {opd.shape}")
    return opd


class FourierZwfs:
    """Full Fourier model of the ZWFS (HCIPy ``ZernikeWavefrontSensorOptics``).

    Parameters
    ----------
    pupil : Pupil, optional
        Pupil grid (default the 128 px LUVOIR-A pupil).
    dot_diameter_lod : float
        Dot diameter in lambda/D at ``wavelength_m``.
    phase_step_rad : float
        Phase shift of the dot, theta.
    wavelength_m : float
        Wavelength of the monochromatic model.
    dot_samples : int
        Focal-plane samples across the dot (HCIPy's ``num_pix``).
    """

    def __init__(self, pupil: Pupil | None = None, dot_diameter_lod: float = DEFAULT_DOT_DIAMETER_LOD,
                 phase_step_rad: float = DEFAULT_PHASE_STEP_RAD,
                 wavelength_m: float = DEFAULT_WAVELENGTH_M, dot_samples: int = 64):
        if not dot_diameter_lod > 0:
            raise ValueError(f"dot_diameter_lod must be > 0, got {dot_diameter_lod}")
        if not wavelength_m > 0:
            raise ValueError(f"wavelength_m must be > 0, got {wavelength_m}")
        self.pupil = pupil if pupil is not None else make_luvoir_a_pupil()
        self.dot_diameter_lod = float(dot_diameter_lod)
        self.phase_step_rad = float(phase_step_rad)
        self.wavelength_m = float(wavelength_m)
        self._grid = self.pupil.hcipy_grid()
        self._optics = hcipy.ZernikeWavefrontSensorOptics(
            self._grid, phase_step=phase_step_rad, phase_dot_diameter=dot_diameter_lod,
            num_pix=dot_samples, pupil_diameter=self.pupil.diameter_m,
            reference_wavelength=wavelength_m)
        self._amplitude = hcipy.Field(np.asarray(self.pupil.amplitude, dtype=float).ravel(),
                                      self._grid)

    @property
    def grid_size_px(self) -> int:
        return self.pupil.grid_size_px

    @property
    def amplitude(self) -> np.ndarray:
        """Pupil transmission P (n, n)."""
        return np.asarray(self.pupil.amplitude, dtype=float)

    def field(self, opd_m) -> np.ndarray:
        """Complex output field (n, n) for an input OPD map (n, n)."""
        opd = _check_opd(opd_m, self.grid_size_px)
        phase = 2 * np.pi * opd.ravel() / self.wavelength_m
        wf = hcipy.Wavefront(self._amplitude * np.exp(1j * phase), self.wavelength_m)
        out = self._optics.forward(wf).electric_field
        return np.asarray(out).reshape(self.grid_size_px, self.grid_size_px)

    def intensity(self, opd_m) -> np.ndarray:
        """Normalized output intensity (n, n)."""
        return np.abs(self.field(opd_m)) ** 2

    def dot_amplitude(self) -> np.ndarray:
        """b = FT^-1[M FT(P)], real (n, n), from the unaberrated output field."""
        zero = np.zeros((self.grid_size_px, self.grid_size_px))
        b = (self.field(zero) - self.pupil.amplitude) / (np.exp(1j * self.phase_step_rad) - 1)
        return b.real


class FastZwfs:
    """Per-pixel N'Diaye model of the ZWFS, with b precomputed.

    Parameters
    ----------
    amplitude : ndarray (n, n)
        Pupil transmission P.
    dot_amplitude : ndarray (n, n)
        b, the real amplitude diffracted by the dot.
    phase_step_rad : float
    wavelength_m : float
    """

    def __init__(self, amplitude, dot_amplitude, phase_step_rad: float = DEFAULT_PHASE_STEP_RAD,
                 wavelength_m: float = DEFAULT_WAVELENGTH_M):
        p = np.asarray(amplitude, dtype=float)
        b = np.asarray(dot_amplitude, dtype=float)
        if p.ndim != 2 or p.shape[0] != p.shape[1] or b.shape != p.shape:
            raise ValueError(f"amplitude and dot_amplitude must be the same square shape, "
                             f"got {p.shape} and {b.shape}")
        if not wavelength_m > 0:
            raise ValueError(f"wavelength_m must be > 0, got {wavelength_m}")
        self.amplitude = p
        self.dot_amplitude = b
        self.phase_step_rad = float(phase_step_rad)
        self.wavelength_m = float(wavelength_m)
        one_minus_cos = 1 - np.cos(self.phase_step_rad)
        # Precomputed terms: I = c0 + c_sin sin(phi) - c_cos cos(phi).
        self._c0 = p ** 2 + 2 * b ** 2 * one_minus_cos
        self._c_sin = 2 * p * b * np.sin(self.phase_step_rad)
        self._c_cos = 2 * p * b * one_minus_cos
        self._k = 2 * np.pi / self.wavelength_m

    @classmethod
    def from_fourier(cls, model: FourierZwfs) -> "FastZwfs":
        """The fast model with b taken from a full Fourier model."""
        return cls(model.pupil.amplitude, model.dot_amplitude(), model.phase_step_rad,
                   model.wavelength_m)

    @property
    def grid_size_px(self) -> int:
        return self.amplitude.shape[0]

    def intensity(self, opd_m) -> np.ndarray:
        """Normalized output intensity (n, n)."""
        phase = self._k * _check_opd(opd_m, self.grid_size_px)
        return self._c0 + self._c_sin * np.sin(phase) - self._c_cos * np.cos(phase)

    def phase_gain(self) -> np.ndarray:
        """dI/dphi at phi = 0, 2 P b sin(theta), (n, n)."""
        return self._c_sin.copy()


def make_zwfs_pair(pupil: Pupil | None = None, **kwargs) -> tuple[FourierZwfs, FastZwfs]:
    """A full model and the fast model derived from it (kwargs go to FourierZwfs)."""
    full = FourierZwfs(pupil, **kwargs)
    return full, FastZwfs.from_fourier(full)
