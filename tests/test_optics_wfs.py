"""ZWFS models, camera noise and calibration (issue 5)."""
import numpy as np
import pytest

from eclips_disturbance.pupil import bin_image
from eclips_disturbance.synthetic import generate_sample
from eclips_wfs.calibration import Calibration, calibrate, plot_calibration
from eclips_wfs.detector import ZwfsDetector
from eclips_wfs.zwfs import FastZwfs, make_zwfs_pair


@pytest.fixture(scope="module")
def models():
    return make_zwfs_pair()


@pytest.fixture(scope="module")
def basis():
    return generate_sample("B", duration_s=0.05).modes_m[:20]


@pytest.fixture(scope="module")
def cal64(models, basis):
    det = ZwfsDetector(models[1], pixels_across=64)
    return det, calibrate(det, basis, basis_id="sample_b_pca", pupil_id="luvoir_a_128px")


def test_dot_amplitude_matches_ndiaye_numbers(models):
    full, fast = models
    b = fast.dot_amplitude[full.pupil.mask]
    assert 0.40 < b.mean() < 0.48          # 0.44 for a 1.06 lambda/D dot
    assert b.min() > 0.3 and b.max() < 0.55


def test_fast_matches_full_on_sample_c(models):
    full, fast = models
    series = generate_sample("C", duration_s=0.05)
    mask = full.pupil.mask
    i0 = fast.intensity(np.zeros(mask.shape))
    for k in (0, 7, 15):
        opd = series.opd_m(k)
        assert 50e-12 < opd[mask].std() < 250e-12   # sample-C level (114 pm rms)
        ref, approx = full.intensity(opd), fast.intensity(opd)
        signal = (ref - i0)[mask]
        diff = (ref - approx)[mask]
        # Measured: diff rms 15 % of the signal rms, mostly a uniform offset
        # (the aberration's low orders leak into the dot and change b); without
        # that offset 4-6 %; max 3e-4 of I0.
        assert np.sqrt(np.mean(diff ** 2)) < 0.20 * np.sqrt(np.mean(signal ** 2))
        assert diff.std() < 0.10 * signal.std()
        assert np.abs(ref - approx).max() < 1e-3 * i0.max()


def test_linear_reconstruction_recovers_10pm(cal64, basis):
    det, cal = cal64
    rng = np.random.default_rng(1)
    coeffs = rng.standard_normal(len(basis))
    coeffs *= 10e-12 / np.linalg.norm(coeffs)   # modes are orthonormal: 10 pm rms total
    opd = np.tensordot(coeffs, basis, axes=1)
    est = cal.reconstruct(det.image_e(opd, 0.0, 1e-3))
    assert np.linalg.norm(est - coeffs) < 0.01 * np.linalg.norm(coeffs)


def test_interaction_matrix_full_rank(cal64):
    _, cal = cal64
    sv = np.linalg.svd(cal.interaction_matrix, compute_uv=False)
    assert np.linalg.matrix_rank(cal.interaction_matrix) == 20
    assert sv[-1] / sv[0] > 1e-3


def test_pixel_photon_noise_matches_closed_form(models):
    _, fast = models
    det = ZwfsDetector(fast, pixels_across=128, read_noise_e=1.0)
    nph = det.photons_per_pixel(8.0, 1e-3)       # ~ 4 photons: read noise matters too
    ref_e = det.reference_image_e(8.0, 1e-3)
    gain = fast.phase_gain()
    rng = np.random.default_rng(2)
    pix = fast.amplitude > 0.99
    frames = det.add_noise(np.broadcast_to(ref_e[pix], (4000, int(pix.sum()))), rng)
    sigma_mc = ((frames - ref_e[pix]) / (nph * gain[pix])).std(axis=0)
    sigma_model = np.sqrt(ref_e + det.read_noise_e ** 2)[pix] / (nph * gain[pix])
    ratio = sigma_mc / sigma_model
    assert abs(np.median(ratio) - 1) < 0.02
    assert np.percentile(np.abs(ratio - 1), 90) < 0.10
    # Photon-only closed form sigma sqrt(N) = sqrt(I0) / (2 b sin theta): median 0.80.
    i0 = det.reference_normalized()[pix]
    closed = np.sqrt(i0) / (2 * fast.dot_amplitude[pix] * np.sin(fast.phase_step_rad))
    assert 0.7 < np.median(closed) < 0.9


def test_modal_noise_covariance_matches_monte_carlo(cal64):
    det, cal = cal64
    magnitude_v, exposure_s = 6.0, 1e-3
    nph = det.photons_per_pixel(magnitude_v, exposure_s)
    ref_e = det.reference_image_e(magnitude_v, exposure_s)
    rng = np.random.default_rng(3)
    frames = det.add_noise(np.broadcast_to(ref_e, (1500,) + ref_e.shape), rng)
    est = np.array([cal.reconstruct(f) for f in frames])
    var_mc = est.var(axis=0)
    var_model = np.diag(cal.noise_covariance_m2(nph, det.read_noise_e))
    # 1500 frames: 3.7 % standard error on one variance; 4 sigma per mode (a chance
    # failure of any of 20 modes ~0.1 %), and the mean of 20 ratios to 2 % (2.4 sigma).
    np.testing.assert_allclose(var_mc, var_model, rtol=0.15)
    assert abs(np.mean(var_mc / var_model) - 1) < 0.02
    # The reconstructor's own variance at each frame's flux, as the RTC takes it from every image.
    var_rtc = np.mean([cal.noise_variance_m2(f, det.read_noise_e) for f in frames[:100]], axis=0)
    np.testing.assert_allclose(var_mc, var_rtc, rtol=0.15)
    assert abs(np.mean(var_mc / var_rtc) - 1) < 0.02
    with pytest.raises(ValueError, match="no flux"):
        cal.noise_variance_m2(np.zeros_like(ref_e), 1.0)
    with pytest.raises(ValueError, match="read_noise_e"):
        cal.noise_variance_m2(ref_e, -1.0)


def test_calibration_roundtrip_and_plots(cal64, tmp_path):
    det, cal = cal64
    path = cal.save(tmp_path / "cal.npz")
    back = Calibration.load(path)
    assert back.basis_id == "sample_b_pca" and back.pixels_across == 64
    np.testing.assert_array_equal(back.reconstructor, cal.reconstructor)
    img = det.image_e(np.zeros((128, 128)), 2.0, 1e-2, np.random.default_rng(0))
    np.testing.assert_allclose(back.reconstruct(img), cal.reconstruct(img))
    paths = plot_calibration(cal, tmp_path, photons_per_pixel=1e4)
    assert all(p.exists() and p.stat().st_size > 1000 for p in paths)


@pytest.mark.parametrize("n", [8, 16, 32, 64, 128])
def test_binning_conserves_mean(models, n):
    _, fast = models
    img = fast.intensity(np.zeros((128, 128)))
    assert bin_image(img, n).shape == (n, n)
    assert bin_image(img, n).mean() == pytest.approx(img.mean())


def test_bad_inputs_raise(models, cal64):
    _, fast = models
    det, cal = cal64
    with pytest.raises(ValueError, match="opd_m"):
        fast.intensity(np.zeros((64, 64)))
    with pytest.raises(ValueError, match="pixels_across"):
        ZwfsDetector(fast, pixels_across=48)
    with pytest.raises(ValueError, match="image_e"):
        cal.reconstruct(np.ones((32, 32)))
    with pytest.raises(ValueError, match="amplitude"):
        FastZwfs(np.ones((4, 4)), np.ones((4, 5)))
