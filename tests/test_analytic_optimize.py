"""Residual integrals, optimal integrator gains and the predictive (ARMA 2,2) optimum."""
import numpy as np
import pytest
from scipy.integrate import trapezoid

from eclips_analysis.contrast_model import ModalContrastModel, stand_in_model
from eclips_rtc.optimize import (ResidualModel, extend_psd, optimize_integrator,
                                 optimize_predictive)
from eclips_rtc.transfer import LoopModel, is_stable, loop_tfs

F_HZ = np.linspace(0.0, 200.0, 513)


def _psd(amplitude, exponent=-1.7, line_hz=None, line_amp=0.0):
    f = np.maximum(F_HZ, F_HZ[1])
    psd = amplitude * f ** exponent
    if line_hz is not None:
        psd = psd + line_amp * np.exp(-0.5 * ((F_HZ - line_hz) / 0.5) ** 2)
    return psd


@pytest.fixture(scope="module")
def psds():
    return np.array([_psd(1e-24, line_hz=16.5, line_amp=3e-22), _psd(3e-25, -1.5),
                     _psd(1e-25, -2.0, line_hz=0.9, line_amp=1e-23)])


def test_residual_is_the_paper_integral(psds):
    loop = LoopModel(100.0)
    model = ResidualModel(F_HZ, psds, loop)
    a, b, noise = [0.3], [1.0], np.array([1e-27, 1e-26, 1e-25])
    rej, _ = loop_tfs(F_HZ, loop, a, b)
    f_n = np.linspace(0, 50, 1025)
    _, hn = loop_tfs(f_n, loop, a, b)
    expected = trapezoid(np.abs(rej) ** 2 * psds, F_HZ, axis=1) \
        + noise * trapezoid(np.abs(hn) ** 2, f_n)
    np.testing.assert_allclose(model.residual_variance(a, b, noise), expected, rtol=1e-10)
    np.testing.assert_allclose(model.integrator_costs([0.3], noise)[0], expected, rtol=1e-10)
    np.testing.assert_allclose(model.open_loop_var_m2, trapezoid(psds, F_HZ, axis=1))


def test_extension_above_series_nyquist():
    psd = _psd(1e-24, -2.0)[None]
    f_zero, p_zero = extend_psd(F_HZ, psd, 500.0, "zero")
    f_pl, p_pl = extend_psd(F_HZ, psd, 500.0, "powerlaw")
    assert f_pl[-1] >= 500.0 and np.all(p_zero[0, F_HZ.size:] == 0)
    np.testing.assert_allclose(p_pl[0, F_HZ.size:], 1e-24 * f_pl[F_HZ.size:] ** -2.0, rtol=1e-6)
    with pytest.raises(ValueError, match="above_nyquist"):
        extend_psd(F_HZ, psd, 500.0, "flat")


@pytest.mark.parametrize("rate_hz,noise", [(1000.0, 1e-27), (1000.0, 1e-25), (100.0, 1e-26)])
def test_optimal_gain_beats_every_grid_gain(psds, rate_hz, noise):
    model = ResidualModel(F_HZ, psds, LoopModel(rate_hz))
    noise_psd = noise * np.ones(3)
    solution = optimize_integrator(model, noise_psd)
    grid = np.linspace(0.0, model.g_max * 0.999, 1500)
    costs = model.integrator_costs(grid, noise_psd)
    assert np.all(solution.residual_var_m2 <= costs.min(axis=0) * (1 + 1e-6))
    assert np.all(solution.gains >= 0) and np.all(solution.gains < model.g_max)
    assert np.all(solution.residual_var_m2 <= solution.open_loop_var_m2)


def test_gain_is_zero_when_noise_dominates(psds):
    model = ResidualModel(F_HZ, psds, LoopModel(1000.0))
    solution = optimize_integrator(model, np.full(3, 1e-18))
    np.testing.assert_array_equal(solution.gains, 0.0)
    np.testing.assert_allclose(solution.residual_var_m2, solution.open_loop_var_m2)
    # With no noise at all the best gain is high and the residual far lower.
    clean = optimize_integrator(model, np.zeros(3))
    assert np.all(clean.gains > 0.2)
    assert np.all(clean.residual_var_m2 < 0.5 * clean.open_loop_var_m2)


def test_predictive_never_worse_than_integrator_and_stable(psds):
    loop = LoopModel(100.0)
    model = ResidualModel(F_HZ, psds, loop)
    noise_psd = np.array([1e-27, 1e-26, 1e-25])
    integrator = optimize_integrator(model, noise_psd)
    predictive = optimize_predictive(model, noise_psd, integrator)
    assert np.all(predictive.residual_var_m2 <= integrator.residual_var_m2 * (1 + 1e-12))
    # The 16.5 Hz line sits above the 100 Hz integrator's bandwidth: prediction must win.
    assert predictive.residual_var_m2[0] < 0.5 * integrator.residual_var_m2[0]
    for k in range(3):
        a, b = predictive.a[k], predictive.b[k]
        assert np.all(np.abs(a[1:]) <= 1) and 0 <= a[0] <= 1 and np.all(np.abs(b) <= 1)
        if a[0] > 0:
            assert is_stable(loop, a, b)
        assert model.mode_cost(k, a, b, noise_psd[k]) == \
            pytest.approx(predictive.residual_var_m2[k], rel=1e-9) or a[0] == 0


def test_contrast_model_linear_in_variance():
    rng = np.random.default_rng(0)
    e0 = 1e-5 * (rng.normal(size=(3, 40)) + 1j * rng.normal(size=(3, 40)))
    de = 1e6 * (rng.normal(size=(3, 4, 40)) + 1j * rng.normal(size=(3, 4, 40)))
    mask = np.zeros(40, bool)
    mask[5:30] = True
    model = ModalContrastModel(e0, de, mask, wavelengths_m=[500e-9, 545e-9, 590e-9])
    var = np.array([1e-24, 4e-24, 0.0, 2e-23])
    expected = np.mean([np.mean(np.abs(e0[w, mask]) ** 2
                                + np.sum(var[:, None] * np.abs(de[w][:, mask]) ** 2, axis=0))
                        for w in range(3)])
    assert model.mean_intensity(var) == pytest.approx(expected, rel=1e-12)
    assert model.mean_intensity(np.stack([var, 2 * var])).shape == (2,)
    with pytest.raises(ValueError, match="modal_variance_m2"):
        model.mean_intensity(var[:3])
    stand_in = stand_in_model(10)
    b_var = np.full(10, (9.9e-12) ** 2 / 10)
    assert stand_in.mean_intensity(b_var) == pytest.approx(9.45e-11)
