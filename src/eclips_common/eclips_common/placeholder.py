"""PLACEHOLDER PHYSICS of the walking skeleton.

Everything here stands in for the real models until the closed-loop work replaces
it: a circular pupil instead of LUVOIR-A, three sinusoidal low-order modes instead
of the telescope series, an ideal linear phase sensor instead of the Zernike WFS,
and a modal DM with exact mode shapes. Nothing in the analysis should be trusted
when these are in use; the nodes log a warning saying so.
"""
from __future__ import annotations

import numpy as np

PLACEHOLDER_WAVELENGTH_M = 545e-9
PLACEHOLDER_AMPLITUDES_M = (10e-12, 6e-12, 3e-12)
PLACEHOLDER_FREQUENCIES_HZ = (0.9, 2.3, 16.5)


def placeholder_basis(grid_size_px: int) -> tuple[np.ndarray, np.ndarray]:
    """Tip, tilt and defocus on a disk, each 1 m rms over the disk.

    Returns
    -------
    modes_m : ndarray, shape (3, n, n)
    mask : ndarray of bool, shape (n, n)
    """
    c = np.linspace(-1, 1, grid_size_px)
    x, y = np.meshgrid(c, c)
    r2 = x ** 2 + y ** 2
    mask = r2 <= 1
    modes = np.stack([x, y, 2 * r2 - 1]) * mask
    modes -= (modes.sum(axis=(1, 2)) / mask.sum())[:, None, None] * mask
    modes /= np.sqrt((modes ** 2).sum(axis=(1, 2)) / mask.sum())[:, None, None]
    return modes, mask


def placeholder_opd_m(time_s: float, modes_m: np.ndarray) -> np.ndarray:
    """Telescope OPD at ``time_s``: one sinusoid per mode."""
    coefficients = np.array(PLACEHOLDER_AMPLITUDES_M) * np.sin(
        2 * np.pi * np.array(PLACEHOLDER_FREQUENCIES_HZ) * time_s)
    return np.tensordot(coefficients, modes_m, axes=1)


def placeholder_image_e(residual_opd_m: np.ndarray, photons_per_pixel: float,
                        rng: np.random.Generator) -> np.ndarray:
    """Ideal linear phase sensor, I = N (1 + phi), with Poisson noise."""
    phase_rad = 2 * np.pi * residual_opd_m / PLACEHOLDER_WAVELENGTH_M
    return rng.poisson(photons_per_pixel * np.clip(1 + phase_rad, 0, None)).astype(float)


def placeholder_reconstruct(image_e: np.ndarray, photons_per_pixel: float,
                            modes_m: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Least-squares modal coefficients [m rms] of the ideal linear sensor's image."""
    opd_m = (image_e / photons_per_pixel - 1) * PLACEHOLDER_WAVELENGTH_M / (2 * np.pi)
    return np.linalg.lstsq(modes_m[:, mask].T, opd_m[mask], rcond=None)[0]
