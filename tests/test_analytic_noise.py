"""Photon budget, per-pixel noise PSD and modal noise propagation."""
import numpy as np
import pytest

from eclips_rtc.noise import (exposure_for_pixel_noise_s, ideal_phase_sensor_interaction_matrix,
                              modal_noise_covariance, modal_noise_psd_m2_per_hz,
                              pixel_noise_psd_rad2_per_hz)
from eclips_wfs.photometry import PhotonBudget, phase_noise_rad


def test_one_picometre_at_ten_pixels_needs_about_one_second():
    # Paper: 1 pm per pixel, 10 px across, M_V = 0 needs ~1 s (beta = 1 here:
    # sigma = 1/sqrt(N)). 5.78e11 ph/s over pi/4 * 100 pixels, 1.15e-5 rad.
    t_s = exposure_for_pixel_noise_s(1e-12, 0.0, 10, beta=1.0)
    assert t_s == pytest.approx(1.02, abs=0.01)
    # Same budget, 64 px: pixel-count scaling (the paper's "almost 100 s" does not follow).
    assert exposure_for_pixel_noise_s(1e-12, 0.0, 64) == pytest.approx(t_s * 64 ** 2 / 100,
                                                                        rel=1e-6)
    # The inversion agrees with the forward model, read noise included.
    budget = PhotonBudget()
    t_faint = exposure_for_pixel_noise_s(1e-11, 12.0, 32, read_noise_e=3.0)
    photons = budget.photons_per_pixel(12.0, t_faint, 32)
    sigma_m = phase_noise_rad(photons, read_noise_e=3.0) * budget.wavelength_m / (2 * np.pi)
    assert sigma_m == pytest.approx(1e-11, rel=1e-9)


def test_pixel_noise_psd_is_one_sided_on_nyquist_band():
    rate = 1000.0
    psd = pixel_noise_psd_rad2_per_hz(5.0, rate, 64)
    photons = PhotonBudget().photons_per_pixel(5.0, 1 / rate, 64)
    # Integral over [0, 1/(2T)] of the flat PSD is the per-frame variance.
    assert psd * rate / 2 == pytest.approx(phase_noise_rad(photons) ** 2, rel=1e-12)
    # Photon-limited: 10x the rate gives 10x the variance per frame, same PSD level.
    assert pixel_noise_psd_rad2_per_hz(5.0, 100.0, 64, read_noise_e=0.0) == \
        pytest.approx(pixel_noise_psd_rad2_per_hz(5.0, 1000.0, 64, read_noise_e=0.0))


def test_modal_covariance_uses_gtg_inverse():
    rng = np.random.default_rng(3)
    g = rng.normal(size=(200, 5))
    cov = modal_noise_covariance(g, pixel_noise_var=0.04)
    np.testing.assert_allclose(cov, 0.04 * np.linalg.inv(g.T @ g), rtol=1e-10)
    # Monte Carlo of the least-squares estimate reproduces it.
    noise = 0.2 * rng.normal(size=(20000, 200))
    estimates = noise @ np.linalg.pinv(g).T
    np.testing.assert_allclose(np.cov(estimates.T), cov, rtol=0.05, atol=0.05 * cov.max())
    with pytest.raises(ValueError, match="rank deficient"):
        modal_noise_covariance(np.column_stack([g[:, 0], g[:, 0]]))
    with pytest.raises(ValueError, match="fewer pixels"):
        modal_noise_covariance(g.T)


def _disk(n):
    y, x = (np.mgrid[:n, :n] - (n - 1) / 2) / (n / 2)
    return x ** 2 + y ** 2 <= 1


def test_ideal_sensor_binning_and_noise_scaling():
    n = 64
    mask = _disk(n)
    y, x = (np.mgrid[:n, :n] - (n - 1) / 2) / (n / 2)
    modes = np.stack([np.where(mask, x, 0), np.where(mask, y, 0)])
    modes /= np.sqrt((modes[:, mask] ** 2).mean(axis=1))[:, None, None]
    wl = 545e-9
    g_full = ideal_phase_sensor_interaction_matrix(modes, mask, n, wl)
    # Unbinned, each pixel reads 2 pi OPD / lambda of its own pixel.
    np.testing.assert_allclose(g_full[:, 0], 2 * np.pi / wl * modes[0][mask])
    assert g_full.shape == (mask.sum(), 2)
    g16 = ideal_phase_sensor_interaction_matrix(modes, mask, 16, wl)
    # About pi/4 N^2 pixels count (half-filled rule), as the photon budget assumes.
    assert g16.shape[0] == pytest.approx(np.pi / 4 * 16 ** 2, rel=0.08)
    # For unit-rms modes, diag (G^T G)^-1 ~ (lambda/2pi)^2 / Npix.
    gain = np.diag(modal_noise_covariance(g16))
    np.testing.assert_allclose(gain, (wl / 2 / np.pi) ** 2 / g16.shape[0], rtol=0.1)
    n_psd = modal_noise_psd_m2_per_hz(gain, [0.0, 5.0], 1000.0, 16)
    assert n_psd.shape == (2, 2)
    assert n_psd[1, 0] / n_psd[0, 0] == pytest.approx(10 ** 2, rel=0.01)
    with pytest.raises(ValueError, match="pixels_across"):
        ideal_phase_sensor_interaction_matrix(modes, mask, 100, wl)
