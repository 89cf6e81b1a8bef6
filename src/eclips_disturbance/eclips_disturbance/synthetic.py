"""Synthetic LUVOIR-A telescope OPD time series with the paper's statistics.

The Lockheed Martin integrated-model series analysed by the paper (samples A,
B, C: 20 s at 400 Hz, 3.2, 9.9 and 114 pm rms) are not public. This module
builds series with the statistics the paper publishes, from a generative model:

* **Spatial modes** are structural mode shapes made of segment rigid-body
  motions (piston, tip, tilt of each of the 120 segments). The three leading
  shapes vary along the pupil's vertical axis (y): a vertical bending seen as
  segment tilts about the horizontal axis (segment-level, mid spatial
  frequency), a smooth vertical curvature the segments follow as one surface
  (low order: the one mode not dominated by mid spatial frequencies) and
  row-wise segment pistons. The others combine random segment motions under
  smooth envelopes. The shapes are orthonormalised over the pupil mask (1 m
  rms each) in that order.
* **Temporal coefficients** are independent Gaussian processes synthesised in
  the Fourier domain (Timmer & Koenig 1995): broken power laws, flat below
  1 Hz (the paper ignores dynamics below about 1 Hz) and ``f**alpha`` above with
  ``alpha`` drawn in [-2, -1.5]; plus lightly damped structural resonances, a
  16.5 Hz line in mode 1 and a 0.9 Hz line in mode 2 for the structural samples.
  The power laws are defined in physical frequency, so a series generated above
  400 Hz simply continues them up to its own Nyquist frequency (an
  extrapolation: the model series say nothing above 200 Hz).
* **Calibration**: each generated component (continuum or line of each mode)
  is scaled so that its realised variance over the generated window equals its
  target share of the sample's total variance. The targets are the paper's
  published fractions for sample B (PC1 40 % of which 20 % in the 16.5 Hz line,
  PC2 22 %, PC3 14 %, PC4-8 20 %, the remaining 4 % over 32 weaker modes);
  samples A and C reuse the recipe with their own random structure and rms.
  The PCA statistics are not imposed: they come out of the PCA of the
  generated frames (finite-sample cross-correlations mix the modes slightly).
* **Random pistons**: 120 independent segment pistons, equal variance per
  segment, pure ``f**-1`` PSD from ``1 / duration_s`` up, 110 pm total rms.

Frames are never stored: a `ModalSeries` keeps the modes and coefficients and
synthesises frames on demand (8000 frames of 128 x 128 float64 would be 1 GB).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .pupil import DEFAULT_GRID_SIZE_PX, Pupil, make_luvoir_a_pupil

SAMPLE_NAMES = ("A", "B", "C", "pistons")
DEFAULT_DURATION_S = 20.0
DEFAULT_RATE_HZ = 400.0
DEFAULT_SEED = 2021

#: Total OPD rms of each sample [m] (paper, section 2).
SAMPLE_RMS_M = {"A": 3.2e-12, "B": 9.9e-12, "C": 114e-12, "pistons": 110e-12}

#: Variance fractions of the structural modes (sum 1): PC1-3 76 %, PC1-8 96 %.
_LEADING_FRACTIONS = (0.40, 0.22, 0.14, 0.08, 0.05, 0.035, 0.022, 0.013)
_NUM_WEAK_MODES = 32
#: Structural resonances: (mode, frequency [Hz], share of the total variance).
_LINES = ((0, 16.5, 0.20), (1, 0.9, 0.08))
_LINE_QUALITY_FACTOR = 100.0
_KNEE_HZ = 1.0
_EXPONENT_RANGE = (-2.0, -1.5)
_PISTON_EXPONENT = -1.0


@dataclass(frozen=True)
class ModalSeries:
    """An OPD time series held as spatial modes times temporal coefficients.

    Attributes
    ----------
    modes_m : ndarray, shape (K, n, n)
        Spatial modes, each 1 m rms over ``pupil.mask`` and zero outside it.
    coefficients_m : ndarray, shape (T, K)
        Modal coefficients of each frame [m rms over the pupil].
    rate_hz : float
        Frame rate of the series.
    pupil : Pupil
        Pupil the modes are sampled on.
    name : str
        Sample name ("A", "B", "C", "pistons" or a user label).
    """

    modes_m: np.ndarray
    coefficients_m: np.ndarray
    rate_hz: float
    pupil: Pupil
    name: str

    @property
    def num_frames(self) -> int:
        return self.coefficients_m.shape[0]

    @property
    def num_modes(self) -> int:
        return self.modes_m.shape[0]

    @property
    def duration_s(self) -> float:
        return self.num_frames / self.rate_hz

    def opd_m(self, k: int) -> np.ndarray:
        """Frame ``k`` as an (n, n) OPD map [m]."""
        return np.tensordot(self.coefficients_m[k], self.modes_m, axes=1)

    def opd_frames_m(self, start: int, stop: int) -> np.ndarray:
        """Frames ``start:stop`` as a (stop - start, n, n) cube [m]."""
        return np.tensordot(self.coefficients_m[start:stop], self.modes_m, axes=1)

    def opd_cube_m(self) -> np.ndarray:
        """All frames, (T, n, n) [m]. Memory: T n^2 float64; prefer `opd_m`."""
        return self.opd_frames_m(0, self.num_frames)


def sample_basis_id(name: str) -> str:
    """Basis identifier of a sample's PCA, e.g. ``"sample_b_pca"``."""
    return "pistons_pca" if name == "pistons" else f"sample_{name.lower()}_pca"


def generate_sample(name: str, duration_s: float = DEFAULT_DURATION_S,
                    rate_hz: float = DEFAULT_RATE_HZ,
                    grid_size_px: int = DEFAULT_GRID_SIZE_PX,
                    seed: int = DEFAULT_SEED) -> ModalSeries:
    """Generate one synthetic sample.

    Parameters
    ----------
    name : {"A", "B", "C", "pistons"}
        Which sample: structural samples A (3.2 pm), B (9.9 pm), C (114 pm),
        or 120 random segment pistons (110 pm).
    duration_s : float
        Length of the series.
    rate_hz : float
        Frame rate. Above 400 Hz the power laws continue to the new Nyquist
        frequency (extrapolation beyond what the model series cover).
    grid_size_px : int
        Pixels across the pupil grid.
    seed : int
        Seed of the random generator; the same arguments give the same series.

    Returns
    -------
    ModalSeries
    """
    if name not in SAMPLE_NAMES:
        raise ValueError(f"name must be one of {SAMPLE_NAMES}, got {name!r}")
    if not duration_s > 0:
        raise ValueError(f"duration_s must be > 0, got {duration_s}")
    if not rate_hz > 0:
        raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
    num_frames = int(round(duration_s * rate_hz))
    if num_frames < 16:
        raise ValueError(f"duration_s * rate_hz must give >= 16 frames, got {num_frames}")
    pupil = make_luvoir_a_pupil(grid_size_px)
    # One stream per sample so that A, B and C differ in structure and noise.
    rng = np.random.default_rng([seed, SAMPLE_NAMES.index(name)])
    if name == "pistons":
        modes_m = _segment_piston_modes(pupil)
        num_modes = modes_m.shape[0]
        coefficients_m = np.stack(
            [_power_law_noise(rng, num_frames, rate_hz, _PISTON_EXPONENT,
                              knee_hz=1.0 / duration_s) for _ in range(num_modes)], axis=1)
        fractions = np.full(num_modes, 1.0 / num_modes)
        coefficients_m *= np.sqrt(fractions) * SAMPLE_RMS_M[name]
    else:
        modes_m = _structural_modes(pupil, rng)
        coefficients_m = _structural_coefficients(rng, num_frames, rate_hz) * SAMPLE_RMS_M[name]
    return ModalSeries(modes_m=modes_m, coefficients_m=coefficients_m,
                       rate_hz=float(rate_hz), pupil=pupil, name=name)


def _power_law_noise(rng: np.random.Generator, num_frames: int, rate_hz: float,
                     exponent: float, knee_hz: float) -> np.ndarray:
    """Zero-mean Gaussian series of unit realised variance, PSD flat below
    ``knee_hz`` and proportional to ``f**exponent`` above."""
    f_hz = np.fft.rfftfreq(num_frames, 1.0 / rate_hz)
    psd = np.maximum(f_hz, knee_hz) ** exponent
    psd[0] = 0.0  # zero mean: a static offset is no dynamic aberration
    return _synthesise(rng, psd, num_frames)


def _resonance(rng: np.random.Generator, num_frames: int, rate_hz: float,
               frequency_hz: float) -> np.ndarray:
    """Lightly damped structural mode driven by white noise (unit variance)."""
    f_hz = np.fft.rfftfreq(num_frames, 1.0 / rate_hz)
    psd = 1.0 / ((frequency_hz**2 - f_hz**2) ** 2
                 + (f_hz * frequency_hz / _LINE_QUALITY_FACTOR) ** 2)
    psd[0] = 0.0
    return _synthesise(rng, psd, num_frames)


def _synthesise(rng: np.random.Generator, psd: np.ndarray, num_frames: int) -> np.ndarray:
    """Random-phase, Gaussian-amplitude series with the given PSD shape,
    scaled to unit realised variance (the calibration step)."""
    spectrum = (rng.standard_normal(psd.size) + 1j * rng.standard_normal(psd.size)) * np.sqrt(psd)
    series = np.fft.irfft(spectrum, n=num_frames)
    return series / series.std()


def _structural_coefficients(rng: np.random.Generator, num_frames: int,
                             rate_hz: float) -> np.ndarray:
    """(T, K) coefficients of unit total variance split as the paper's sample B."""
    weak = np.geomspace(1.0, 0.05, _NUM_WEAK_MODES)
    fractions = np.concatenate([_LEADING_FRACTIONS, weak * (1.0 - sum(_LEADING_FRACTIONS)) / weak.sum()])
    exponents = rng.uniform(*_EXPONENT_RANGE, size=fractions.size)
    continuum = fractions.copy()
    for mode, _, share in _LINES:
        continuum[mode] -= share
    coefficients = np.empty((num_frames, fractions.size))
    for i, (exponent, variance) in enumerate(zip(exponents, continuum)):
        coefficients[:, i] = np.sqrt(variance) * _power_law_noise(rng, num_frames, rate_hz, exponent, _KNEE_HZ)
    for mode, frequency_hz, share in _LINES:
        coefficients[:, mode] += np.sqrt(share) * _resonance(rng, num_frames, rate_hz, frequency_hz)
    # The realised line-continuum cross term is removed from each mode's
    # variance, so that the total is exactly the target.
    return coefficients * np.sqrt(fractions) / coefficients.std(axis=0)


def _segment_geometry(pupil: Pupil) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pixel segment labels (on the mask) and segment centres (x, y) [m]."""
    x_m, y_m = pupil.coordinates_m
    labels = np.where(pupil.mask, pupil.segment_index, -1).ravel()
    inside = labels >= 0
    counts = np.bincount(labels[inside], minlength=pupil.num_segments)
    xc_m = np.bincount(labels[inside], x_m.ravel()[inside], pupil.num_segments) / counts
    yc_m = np.bincount(labels[inside], y_m.ravel()[inside], pupil.num_segments) / counts
    return labels, inside, xc_m, yc_m


def _rigid_body_map(pupil: Pupil, piston: np.ndarray, tip: np.ndarray, tilt: np.ndarray) -> np.ndarray:
    """OPD (n*n,) of segments moved by piston and by tip/tilt (in units of the
    OPD change across a segment's half width, along x and y)."""
    x_m, y_m = pupil.coordinates_m
    labels, inside, xc_m, yc_m = _segment_geometry(pupil)
    half_width_m = 0.61  # half the 1.2225 m flat-to-flat width
    opd = np.zeros(labels.size)
    s = labels[inside]
    opd[inside] = (piston[s] + tip[s] * (x_m.ravel()[inside] - xc_m[s]) / half_width_m
                   + tilt[s] * (y_m.ravel()[inside] - yc_m[s]) / half_width_m)
    return opd


def _structural_modes(pupil: Pupil, rng: np.random.Generator) -> np.ndarray:
    """(K, n, n) orthonormal structural mode shapes, the leading three vertical."""
    _, _, xc_m, yc_m = _segment_geometry(pupil)
    u = xc_m / (pupil.diameter_m / 2)
    v = yc_m / (pupil.diameter_m / 2)
    zero = np.zeros_like(u)
    seg_slope = 0.61 / (pupil.diameter_m / 2)  # global slope -> per-segment tilt
    shapes = [
        # Vertical bending: segments tilt about x in proportion to height.
        _rigid_body_map(pupil, 0.3 * v, zero, v),
        # Smooth vertical curvature followed by all segments (low order).
        _rigid_body_map(pupil, v**2 - np.mean(v**2), zero, 2 * v * seg_slope),
        # Row-wise pistons across the height of the primary.
        _rigid_body_map(pupil, np.sin(5 * np.pi * v), zero, 0.3 * np.cos(np.pi * v)),
    ]
    num_modes = len(_LEADING_FRACTIONS) + _NUM_WEAK_MODES
    for _ in range(num_modes - len(shapes)):
        # Random segment motions under a random smooth envelope.
        envelope = 1 + rng.uniform(-1, 1) * u + rng.uniform(-1, 1) * v
        piston, tip, tilt = rng.standard_normal((3, u.size)) * envelope
        shapes.append(_rigid_body_map(pupil, piston, 0.5 * tip, 0.5 * tilt))
    return _orthonormal_modes(pupil, np.stack(shapes))


def _segment_piston_modes(pupil: Pupil) -> np.ndarray:
    """(120, n, n) unit-rms piston maps of each segment."""
    eye = np.eye(pupil.num_segments)
    zero = np.zeros(pupil.num_segments)
    shapes = np.stack([_rigid_body_map(pupil, eye[i], zero, zero) for i in range(pupil.num_segments)])
    return _orthonormal_modes(pupil, shapes)


def _orthonormal_modes(pupil: Pupil, shapes: np.ndarray) -> np.ndarray:
    """Gram-Schmidt (QR, in the given order) over the mask, 1 m rms each."""
    mask = pupil.mask.ravel()
    q, r = np.linalg.qr(shapes[:, mask].T)
    q *= np.sign(np.diag(r))  # keep each shape's own sign
    modes = np.zeros((shapes.shape[0], mask.size))
    modes[:, mask] = q.T * np.sqrt(mask.sum())
    n = pupil.grid_size_px
    return modes.reshape(-1, n, n)
