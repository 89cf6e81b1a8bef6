"""Acceptance of the synthetic samples: the paper's statistics, measured by the
project's own PCA on each generated sample (20 s at 400 Hz, 64 px grid)."""
import numpy as np
import pytest

from eclips_disturbance import pca as pca_mod
from eclips_disturbance import synthetic

GRID_PX = 64
PAPER_RMS_PM = {"A": 3.2, "B": 9.9, "C": 114.0, "pistons": 110.0}


@pytest.fixture(scope="module")
def bases():
    return {name: pca_mod.pca(synthetic.generate_sample(name, grid_size_px=GRID_PX))
            for name in synthetic.SAMPLE_NAMES}


@pytest.fixture(scope="module")
def sample_b():
    return synthetic.generate_sample("B", grid_size_px=GRID_PX)


@pytest.mark.parametrize("name", synthetic.SAMPLE_NAMES)
def test_total_rms_matches_paper(bases, name):
    rms_pm = np.sqrt(bases[name].total_variance_m2) * 1e12
    assert rms_pm == pytest.approx(PAPER_RMS_PM[name], rel=0.02)


def test_default_series_is_20_s_at_400_hz(sample_b):
    assert sample_b.num_frames == 8000
    assert sample_b.rate_hz == 400.0
    assert sample_b.modes_m.shape[1:] == (GRID_PX, GRID_PX)


def test_modes_are_unit_rms_and_zero_outside_pupil(sample_b):
    mask = sample_b.pupil.mask
    rms = np.sqrt(np.mean(sample_b.modes_m[:, mask] ** 2, axis=1))
    np.testing.assert_allclose(rms, 1.0, rtol=1e-12)
    assert np.all(sample_b.modes_m[:, ~mask] == 0)


def test_sample_b_variance_concentration(bases):
    fraction = bases["B"].variance_fraction
    assert fraction[:3].sum() == pytest.approx(0.76, abs=0.03)
    assert fraction[:8].sum() == pytest.approx(0.96, abs=0.02)


def test_sample_b_16_5_hz_line_holds_20_percent_in_pc1(bases):
    basis = bases["B"]
    line_m2 = pca_mod.band_variance_m2(basis.coefficients_m, basis.rate_hz, (15.0, 18.0))
    assert line_m2[0] / basis.total_variance_m2 == pytest.approx(0.20, abs=0.03)
    assert np.argmax(line_m2) == 0


def test_sample_b_0_9_hz_line_stands_out_in_pc2(bases):
    f_hz, psd = bases["B"].modal_psd(nperseg=2048)
    at_line = np.argmin(np.abs(f_hz - 0.9))
    neighbourhood = (f_hz > 0.1) & (f_hz < 3.0)
    contrast = psd[:, at_line] / np.median(psd[:, neighbourhood], axis=1)
    assert contrast[1] > 5
    assert contrast[1] == contrast[:10].max()


def test_sample_b_psd_slopes_of_pc1_to_10(bases):
    f_hz, psd = bases["B"].modal_psd(nperseg=2048)
    for k in range(10):
        exponent, _ = pca_mod.fit_power_law(f_hz, psd[k], band_hz=(2.0, 150.0),
                                            exclude_hz=((15.0, 18.0),))
        assert -2.1 <= exponent <= -1.4, (k, exponent)


def _low_order_fraction(mode, pupil):
    """Share of a mode's variance fitted by polynomials in x, y up to degree 4."""
    mask = pupil.mask
    x_m, y_m = pupil.coordinates_m
    x, y = x_m[mask] / 7.5, y_m[mask] / 7.5
    terms = np.stack([x**i * y**j for i in range(5) for j in range(5 - i)], axis=1)
    fit, *_ = np.linalg.lstsq(terms, mode[mask], rcond=None)
    return np.sum((terms @ fit) ** 2) / np.sum(mode[mask] ** 2)


def _vertical_gradient_ratio(mode, pupil):
    """rms of d/dy over rms of d/dx, inside segments (gaps excluded)."""
    seg = np.where(pupil.mask, pupil.segment_index, -1)
    same_y = (seg[1:] == seg[:-1]) & (seg[1:] >= 0)
    same_x = (seg[:, 1:] == seg[:, :-1]) & (seg[:, 1:] >= 0)
    gy = np.diff(mode, axis=0)[same_y]
    gx = np.diff(mode, axis=1)[same_x]
    return np.sqrt(np.mean(gy**2) / np.mean(gx**2))


def test_sample_b_mode_shapes(bases, sample_b):
    modes = bases["B"].modes_m
    pupil = sample_b.pupil
    for k in range(3):
        assert _vertical_gradient_ratio(modes[k], pupil) > 2, k
    for k in range(10):
        low = _low_order_fraction(modes[k], pupil)
        if k == 1:
            assert low > 0.5
        else:
            assert low < 0.5, k


def test_pistons_first_10_pcs(bases):
    assert bases["pistons"].variance_fraction[:10].sum() == pytest.approx(0.315, abs=0.05)


@pytest.mark.xfail(strict=True, reason=(
    "honest 20 s f^-1 pistons give ~62 % in 40 PCs, not the paper's 70 +- 5 %"))
def test_pistons_first_40_pcs(bases):
    assert bases["pistons"].variance_fraction[:40].sum() == pytest.approx(0.70, abs=0.05)


def test_pistons_equal_variance_per_segment():
    series = synthetic.generate_sample("pistons", grid_size_px=GRID_PX)
    variance = series.coefficients_m.var(axis=0)
    assert series.num_modes == 120
    np.testing.assert_allclose(variance, variance.mean(), rtol=1e-10)
    f_hz, psd = pca_mod.modal_psd(series.coefficients_m, series.rate_hz, nperseg=2048)
    exponent, _ = pca_mod.fit_power_law(f_hz, psd.mean(axis=0), band_hz=(0.5, 150.0))
    assert exponent == pytest.approx(-1.0, abs=0.15)


def test_generation_is_deterministic_and_seeded():
    a = synthetic.generate_sample("A", duration_s=1.0, grid_size_px=GRID_PX)
    b = synthetic.generate_sample("A", duration_s=1.0, grid_size_px=GRID_PX)
    c = synthetic.generate_sample("A", duration_s=1.0, grid_size_px=GRID_PX, seed=7)
    np.testing.assert_array_equal(a.coefficients_m, b.coefficients_m)
    np.testing.assert_array_equal(a.modes_m, b.modes_m)
    assert np.abs(a.coefficients_m - c.coefficients_m).max() > 0.1 * np.abs(a.coefficients_m).max()


def test_higher_rate_continues_power_law():
    series = synthetic.generate_sample("B", duration_s=4.0, rate_hz=2000.0, grid_size_px=GRID_PX)
    f_hz, psd = pca_mod.modal_psd(series.coefficients_m, series.rate_hz, nperseg=2048)
    exponent, _ = pca_mod.fit_power_law(f_hz, psd[3], band_hz=(250.0, 900.0))
    assert -2.1 <= exponent <= -1.4


def test_frames_on_demand_match_cube():
    series = synthetic.generate_sample("B", duration_s=0.1, grid_size_px=GRID_PX)
    cube = series.opd_cube_m()
    assert cube.shape == (40, GRID_PX, GRID_PX)
    np.testing.assert_allclose(series.opd_m(7), cube[7], rtol=0, atol=1e-25)


@pytest.mark.parametrize("kwargs, word", [
    ({"name": "D"}, "name"), ({"name": "B", "duration_s": -1}, "duration_s"),
    ({"name": "B", "rate_hz": 0}, "rate_hz")])
def test_bad_parameters_refused(kwargs, word):
    with pytest.raises(ValueError, match=word):
        synthetic.generate_sample(grid_size_px=GRID_PX, **kwargs)


def test_pca_of_cube_matches_pca_of_modal_series():
    series = synthetic.generate_sample("B", duration_s=0.5, grid_size_px=GRID_PX)
    from_modal = pca_mod.pca(series)
    from_cube = pca_mod.pca(series.opd_cube_m(), series.pupil.mask, series.rate_hz, num_modes=40)
    np.testing.assert_allclose(from_cube.variance_fraction[:10], from_modal.variance_fraction[:10],
                               rtol=1e-8)
    np.testing.assert_allclose(np.abs(from_cube.modes_m[:5]), np.abs(from_modal.modes_m[:5]),
                               atol=1e-6)
    frame = series.opd_m(3)
    np.testing.assert_allclose(from_modal.reconstruct(from_modal.project(frame)), frame,
                               atol=1e-9 * np.abs(frame).max())


def test_pca_save_load_round_trip(tmp_path):
    basis = pca_mod.pca(synthetic.generate_sample("A", duration_s=0.5, grid_size_px=GRID_PX))
    basis.save(tmp_path / "basis.npz")
    loaded = pca_mod.PcaBasis.load(tmp_path / "basis.npz")
    assert loaded.basis_id == "sample_a_pca"
    assert loaded.pupil_id == "luvoir_a_64px"
    assert loaded.rate_hz == 400.0
    np.testing.assert_array_equal(loaded.modes_m, basis.modes_m)
    np.testing.assert_array_equal(loaded.coefficients_m, basis.coefficients_m)


def test_modal_psd_integrates_to_variance(bases):
    basis = bases["B"]
    f_hz, psd = basis.modal_psd()
    variance = psd.sum(axis=1) * (f_hz[1] - f_hz[0])
    np.testing.assert_allclose(variance[:3], basis.coefficients_m.var(axis=0)[:3], rtol=0.15)
