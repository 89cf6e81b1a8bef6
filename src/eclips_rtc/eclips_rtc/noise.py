"""Wavefront-sensor noise: per-pixel noise PSD and its propagation to modes.

Conventions (see docs/analytic_model.md)
----------------------------------------
* The WFS measures phase in radians at the budget's wavelength; a pixel's
  noise is ``sigma_phi = photometry.phase_noise_rad(...)`` [rad rms].
* The noise is white in time and one-sided on [0, 1/(2T)]: its PSD is
  ``N = 2 T sigma_phi^2`` [rad^2/Hz] so that its integral over [0, 1/(2T)]
  is ``sigma_phi^2`` (the paper's ``N_N = 2 (S/N)^-2 T`` with beta folded in).
* Interaction matrices ``G`` (Npix x Nmodes) map modal coefficients in metres
  (modes of 1 m rms) to pixel phase in radians, so ``(G^T G)^-1 sigma^2`` is a
  modal covariance in m^2 when ``sigma^2`` is in rad^2 and modal noise PSDs
  are in m^2/Hz, the units of the disturbance PSDs.
"""
from __future__ import annotations

import numpy as np

from eclips_wfs.photometry import PhotonBudget, phase_noise_rad


def modal_noise_covariance(interaction_matrix, pixel_noise_var=1.0):
    """Covariance of the least-squares modal estimate for white pixel noise.

    For ``s = G a + eta`` with ``<eta eta^T> = sigma^2 I`` the estimate
    ``G^+ s`` with ``G^+ = (G^T G)^-1 G^T`` has covariance
    ``(G^T G)^-1 sigma^2`` (the paper's later ``(G G^T)^-1`` is a slip: that
    matrix is Npix x Npix and singular).

    Parameters
    ----------
    interaction_matrix : array_like, shape (Npix, K)
        Pixel signal per unit modal coefficient (e.g. rad per m).
    pixel_noise_var : float or array_like, shape (Npix,)
        Noise variance of each pixel in the signal's units squared; a vector
        gives the weighted form ``(G^T W^-1 G)^-1`` with ``W = diag(var)``.

    Returns
    -------
    ndarray, shape (K, K)
        Modal noise covariance (e.g. m^2 for G in rad/m and var in rad^2).
    """
    g = np.asarray(interaction_matrix, dtype=float)
    if g.ndim != 2:
        raise ValueError(f"interaction_matrix must be 2-D (Npix, K), got shape {g.shape}")
    if not np.all(np.isfinite(g)):
        raise ValueError("interaction_matrix contains non-finite values")
    npix, nmodes = g.shape
    if npix < nmodes:
        raise ValueError(f"interaction_matrix has fewer pixels ({npix}) than modes ({nmodes})")
    var = np.asarray(pixel_noise_var, dtype=float)
    if var.ndim not in (0, 1) or (var.ndim == 1 and var.shape != (npix,)):
        raise ValueError(f"pixel_noise_var must be a scalar or shape ({npix},), got {var.shape}")
    if not np.all(np.isfinite(var)) or np.any(var <= 0):
        raise ValueError("pixel_noise_var must be finite and > 0")
    weights = np.broadcast_to(1.0 / var, (npix,))
    normal = g.T @ (weights[:, None] * g)
    if np.linalg.matrix_rank(normal) < nmodes:
        raise ValueError("interaction_matrix is rank deficient: some modes are not sensed")
    cov = np.linalg.inv(normal)
    # Symmetrise away round-off so downstream Cholesky/eigh calls behave.
    return 0.5 * (cov + cov.T)


def _overlap_matrix(n_fine: int, n_coarse: int) -> np.ndarray:
    """Length (in fine pixels) of fine pixel j inside coarse pixel i."""
    edges_fine = np.arange(n_fine + 1, dtype=float)
    edges_coarse = np.linspace(0.0, n_fine, n_coarse + 1)
    lo = np.maximum(edges_coarse[:-1, None], edges_fine[None, :-1])
    hi = np.minimum(edges_coarse[1:, None], edges_fine[None, 1:])
    return np.clip(hi - lo, 0.0, None)


def ideal_phase_sensor_interaction_matrix(modes_m, mask, pixels_across: int,
                                          wavelength_m: float, min_fill: float = 0.5):
    """Interaction matrix of an ideal phase sensor (beta = 1) binned to the WFS.

    Each WFS pixel reads the phase ``2 pi OPD / lambda`` averaged over the
    pupil-mask area it covers. The grid is rebinned by exact area overlap, so
    any ``pixels_across`` works (integer bin factors are a special case).

    Parameters
    ----------
    modes_m : array_like, shape (K, n, n)
        Modes on the pupil grid, OPD in metres per unit (1 m rms) coefficient.
    mask : array_like of bool, shape (n, n)
        Pupil pixels.
    pixels_across : int
        WFS pixels across the grid (the grid side is the pupil diameter).
    wavelength_m : float
        WFS wavelength.
    min_fill : float
        A WFS pixel counts when at least this fraction of its area is pupil
        (0.5 by default: the same rule as ``Pupil.mask``, which gives about
        pi/4 N^2 pixels, the count the photon budget shares photons over).

    Returns
    -------
    ndarray, shape (Npix, K)
        Phase per pixel [rad] per metre of modal coefficient.
    """
    modes = np.asarray(modes_m, dtype=float)
    pupil = np.asarray(mask, dtype=bool)
    if modes.ndim != 3 or modes.shape[1:] != pupil.shape or pupil.shape[0] != pupil.shape[1]:
        raise ValueError(f"modes_m must be (K, n, n) matching a square mask, got {modes.shape} "
                         f"and mask {pupil.shape}")
    n = pupil.shape[0]
    if int(pixels_across) != pixels_across or not 1 <= pixels_across <= n:
        raise ValueError(f"pixels_across must be an integer in [1, {n}], got {pixels_across}")
    if not np.isfinite(wavelength_m) or wavelength_m <= 0:
        raise ValueError(f"wavelength_m must be > 0, got {wavelength_m}")
    if not 0 < min_fill <= 1:
        raise ValueError(f"min_fill must be in (0, 1], got {min_fill}")
    overlap = _overlap_matrix(n, int(pixels_across))
    weight = pupil.astype(float)
    area = overlap @ weight @ overlap.T
    full_area = (n / pixels_across) ** 2
    valid = area >= min_fill * full_area
    summed = np.einsum("ia,kab,jb->kij", overlap, modes * weight, overlap)
    mean_opd = summed[:, valid] / area[valid]
    return (2 * np.pi / wavelength_m) * mean_opd.T


def pixel_noise_psd_rad2_per_hz(magnitude_v, rate_hz: float, pixels_across: int,
                                budget: PhotonBudget | None = None,
                                read_noise_e: float = 1.0, beta: float = 1.0):
    """One-sided per-pixel noise PSD ``2 T sigma_phi^2`` [rad^2/Hz].

    The exposure is the full frame, ``T = 1 / rate_hz``.
    """
    if not np.isfinite(rate_hz) or rate_hz <= 0:
        raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
    budget = PhotonBudget() if budget is None else budget
    period_s = 1.0 / rate_hz
    photons = budget.photons_per_pixel(magnitude_v, period_s, pixels_across)
    sigma_rad = phase_noise_rad(photons, read_noise_e=read_noise_e, beta=beta)
    return 2.0 * period_s * sigma_rad ** 2


def modal_noise_psd_m2_per_hz(noise_gain_m2_per_rad2, magnitude_v, rate_hz: float,
                              pixels_across: int, budget: PhotonBudget | None = None,
                              read_noise_e: float = 1.0, beta: float = 1.0):
    """White modal noise PSD ``N_i = [(G^T G)^-1]_ii 2 T sigma_phi^2`` [m^2/Hz].

    Parameters
    ----------
    noise_gain_m2_per_rad2 : array_like, shape (K,)
        Diagonal of ``modal_noise_covariance(G, 1.0)`` (the paper keeps the
        diagonal only and so do we: modes are controlled independently).
    magnitude_v : float or array_like, shape (M,)

    Returns
    -------
    ndarray, shape (K,) or (M, K)
    """
    gain = np.asarray(noise_gain_m2_per_rad2, dtype=float)
    if gain.ndim != 1 or not np.all(np.isfinite(gain)) or np.any(gain <= 0):
        raise ValueError("noise_gain_m2_per_rad2 must be a 1-D array of finite values > 0")
    pix = pixel_noise_psd_rad2_per_hz(magnitude_v, rate_hz, pixels_across, budget,
                                      read_noise_e, beta)
    return np.multiply.outer(pix, gain)


def exposure_for_pixel_noise_s(opd_noise_m: float, magnitude_v: float, pixels_across: int,
                               budget: PhotonBudget | None = None,
                               read_noise_e: float = 1.0, beta: float = 1.0) -> float:
    """Exposure giving a per-pixel OPD noise of ``opd_noise_m`` (the paper's Fig. 7)."""
    budget = PhotonBudget() if budget is None else budget
    if not np.isfinite(opd_noise_m) or opd_noise_m <= 0:
        raise ValueError(f"opd_noise_m must be > 0, got {opd_noise_m}")
    sigma_rad = 2 * np.pi * opd_noise_m / budget.wavelength_m
    # Invert phase_noise_rad: S/N = N / sqrt(N + RON^2) = u with u = 1/(beta sigma)
    # is the quadratic N^2 - u^2 N - u^2 RON^2 = 0, positive root.
    u2 = 1.0 / (beta * sigma_rad) ** 2
    photons = 0.5 * (u2 + np.sqrt(u2 ** 2 + 4.0 * u2 * read_noise_e ** 2))
    rate_per_pixel = budget.photons_per_pixel(magnitude_v, 1.0, pixels_across)
    return float(photons / rate_per_pixel)
