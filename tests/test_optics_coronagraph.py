"""APLC design (committed), coronagraph models and the modal contrast model (issue 5).

The LP is not re-run: the tests load src/eclips_analysis/data/aplc_luvoir_a_64px.npz.
"""
import numpy as np
import pytest

from eclips_analysis.aplc_design import DEFAULT_DESIGN_PATH, load_design
from eclips_analysis.contrast_model import ModalContrastModel
from eclips_analysis.coronagraph import (AplcCoronagraph, PerfectCoronagraphModel,
                                         full_mean_intensity, linearized_mean_intensity)
from eclips_disturbance.pca import pca
from eclips_disturbance.synthetic import generate_sample


@pytest.fixture(scope="module")
def aplc():
    return AplcCoronagraph()


@pytest.fixture(scope="module")
def sample_b():
    series = generate_sample("B", duration_s=2.0)
    return series, pca(series, num_modes=10)


def test_committed_design_is_small_and_sane():
    assert DEFAULT_DESIGN_PATH.stat().st_size < 1_000_000
    spec, apodizer, info = load_design()
    assert apodizer.shape == (spec.grid_size_px,) * 2
    assert apodizer.min() >= 0 and apodizer.max() <= 1
    np.testing.assert_array_equal(apodizer, apodizer[:, ::-1])   # mirror symmetry
    assert 0.3 < info["throughput"] < 1
    assert spec.fpm_radius_lod == 3.5
    assert (spec.dark_hole_inner_lod, spec.dark_hole_outer_lod) == (3.4, 12.0)


def test_aplc_dark_hole_below_1e10_by_independent_propagation():
    # HCIPy LyotCoronagraph, supersampled spot, finer focal grid and more
    # wavelengths than the LP saw.
    cor = AplcCoronagraph(num_wavelengths=9, focal_sampling_per_lod=4.0)
    per_wl = np.mean(np.abs(cor.e0()[:, cor.dark_hole_mask]) ** 2, axis=1)
    assert per_wl.mean() < 1e-10
    assert per_wl.max() < 2e-10


def test_intensity_quadratic_in_opd_per_mode(aplc, sample_b):
    _, basis = sample_b
    model = aplc.contrast_model(basis.modes_m[:3])
    floor = model.floor_intensity
    for k in range(3):
        excess = []
        for amp in (5e-12, 10e-12, 20e-12):
            # +/- pairs cancel the E0 x dE cross term the long exposure averages out.
            i_pm = [aplc.mean_intensity(s * amp * basis.modes_m[k]) for s in (1, -1)]
            excess.append(np.mean(i_pm) - floor)
        excess = np.array(excess)
        np.testing.assert_allclose(excess / excess[0], [1, 4, 16], rtol=0.01)
        np.testing.assert_allclose(excess[1], model.sensitivity_per_m2[k] * 1e-22, rtol=0.01)


def test_ten_mode_truncation_matches_full_propagation(aplc, sample_b):
    series, basis = sample_b
    frames = np.arange(0, series.num_frames, 40)
    e0, de = aplc.e0(), aplc.mode_fields(basis.modes_m)
    truncated = linearized_mean_intensity(aplc, e0, de, basis.coefficients_m[frames])
    full = full_mean_intensity(aplc, np.array([series.opd_m(k) for k in frames]))
    diff = truncated - full
    # Paper: mean 4.2e-13, std 8.8e-13 on 9.45e-11 (< 1 %).
    assert abs(diff.mean()) < 0.02 * full.mean()
    assert diff.std() < 0.02 * full.mean()


def test_contrast_model_is_modal_contrast_model(aplc, sample_b):
    _, basis = sample_b
    model = aplc.contrast_model(basis.modes_m)
    assert isinstance(model, ModalContrastModel)
    assert model.num_modes == 10
    assert np.all(model.sensitivity_per_m2 > 0)


def test_perfect_coronagraph_alternative(sample_b):
    _, basis = sample_b
    perfect = PerfectCoronagraphModel(num_wavelengths=3)
    model = perfect.contrast_model(basis.modes_m[:5])
    assert model.floor_intensity < 1e-20
    assert np.all(model.sensitivity_per_m2 > 0)


def test_bad_opd_shape_raises(aplc):
    with pytest.raises(ValueError, match="opd_m"):
        aplc.mean_intensity(np.zeros((100, 100)))
