"""Transfer functions, stability boundaries and the controller sign convention."""
import numpy as np
import pytest
from scipy.signal import freqz, lfilter

from eclips_rtc.controllers import ArmaBank, IntegratorBank, stable_delay_frames
from eclips_rtc.transfer import (LoopModel, LoopResponse, closed_loop_poles, controller_tf,
                                 delay_tf, integrator_loop_power, integrator_tf, is_stable,
                                 loop_tfs, max_integrator_gain, max_integrator_gain_discrete,
                                 max_integrator_gain_nyquist, measurement_noise_gain, nyquist_crossover_hz,
                                 open_loop_tf, pole_radius, wfs_tf, zoh_tf)

RATE_HZ = 100.0
T_S = 1.0 / RATE_HZ


def test_boxcar_equals_laplace_form_and_sinc():
    f = np.array([0.3, 7.0, 25.0, 50.0, 80.0])
    p = 2j * np.pi * f
    laplace = (1 - np.exp(-p * T_S)) / (p * T_S)
    np.testing.assert_allclose(wfs_tf(f, T_S), laplace, rtol=1e-12)
    x = np.pi * f * T_S
    np.testing.assert_allclose(np.abs(zoh_tf(f, T_S)), np.abs(np.sin(x) / x), rtol=1e-12)
    # Half-frame lag: phase -pi f T (the DAC line of the paper drops this i).
    np.testing.assert_allclose(np.angle(zoh_tf(f, T_S)), -x, rtol=1e-12)
    assert wfs_tf(0.0, T_S) == pytest.approx(1.0)
    # At Nyquist |sinc(pi/2)| = 2/pi, not the paper's 1/2 sinc.
    assert abs(wfs_tf(50.0, T_S)) == pytest.approx(2 / np.pi)


def test_delay_phase():
    f = np.array([1.0, 10.0, 33.0])
    tau = 1.5 * T_S
    np.testing.assert_allclose(np.abs(delay_tf(f, tau)), 1.0)
    np.testing.assert_allclose(np.unwrap(np.angle(delay_tf(f, tau))), -2 * np.pi * f * tau)


def test_integrator_is_arma_special_case_and_matches_freqz():
    f = np.linspace(0.5, 49.5, 37)
    g = 0.37
    np.testing.assert_allclose(integrator_tf(f, T_S, g), g / (1 - np.exp(-2j * np.pi * f * T_S)))
    np.testing.assert_allclose(integrator_tf(f, T_S, g), controller_tf(f, T_S, [g], [1.0]))
    a, b = [0.6, -0.2, 0.1], [0.7, 0.2]
    _, h = freqz(a, np.concatenate([[1.0], -np.asarray(b)]), worN=2 * np.pi * f * T_S)
    np.testing.assert_allclose(controller_tf(f, T_S, a, b), h, rtol=1e-12)


def test_integrator_pole_at_zero_frequency():
    loop = LoopModel(RATE_HZ)
    f = np.array([0.0, 1e-6, 1e-3])
    rejection, noise = loop_tfs(f, loop, [0.4], [1.0])
    assert rejection[0] == 0.0 and abs(noise[0]) == pytest.approx(1.0)
    # |H| ~ 2 pi f T / g near DC: the integrator pole gives the f^2 slope of |H|^2.
    np.testing.assert_allclose(np.abs(rejection[1:]), 2 * np.pi * f[1:] * T_S / 0.4, rtol=1e-3)
    assert np.abs(integrator_tf(1e-9, T_S, 0.4)) > 1e6


def test_rejection_at_nyquist_closed_form():
    loop = LoopModel(RATE_HZ, delay_frames=1.5)
    g = 0.3
    # At f = 1/(2T): z^-1 = -1, sinc^2 = 4/pi^2, total phase of WFS+DAC+delay is
    # -pi/2 - pi/2 - 3 pi/2 = -5 pi/2, so H_ol = g/2 (4/pi^2) e^{-5i pi/2}.
    h_ol = g / 2 * 4 / np.pi ** 2 * np.exp(-2.5j * np.pi)
    expected = 1.0 / abs(1 + h_ol) ** 2
    rej_sq, _ = integrator_loop_power([50.0], loop, [g])
    assert rej_sq[0, 0] == pytest.approx(expected, rel=1e-10)
    assert abs(open_loop_tf(50.0, loop, [g], [1.0])) == pytest.approx(abs(h_ol))


def test_noise_tf_is_closed_loop_over_wfs():
    loop = LoopModel(RATE_HZ)
    f = np.linspace(0.1, 49.9, 50)
    a, b = [0.5, 0.1, -0.05], [0.8, 0.1]
    h_ol = open_loop_tf(f, loop, a, b)
    rejection, noise = loop_tfs(f, loop, a, b)
    np.testing.assert_allclose(rejection, 1 / (1 + h_ol), rtol=1e-12)
    np.testing.assert_allclose(noise, -(h_ol / (1 + h_ol)) / wfs_tf(f, T_S), rtol=1e-12)


def test_gradients_match_finite_differences():
    response = LoopResponse(np.linspace(0.0, 50.0, 101), LoopModel(RATE_HZ))
    x = np.array([0.5, 0.1, -0.05, 0.8, 0.1])
    rej, noise, d_rej, d_noise = response.tfs_and_gradients(x[:3], x[3:])
    for i in range(5):
        step = np.zeros(5)
        step[i] = 1e-7
        rej_p, noise_p, _, _ = response.tfs_and_gradients((x + step)[:3], (x + step)[3:])
        np.testing.assert_allclose((rej_p - rej) / 1e-7, d_rej[i], rtol=1e-4, atol=1e-6)
        np.testing.assert_allclose((noise_p - noise) / 1e-7, d_noise[i], rtol=1e-4, atol=1e-6)


def test_nyquist_gain_limit_for_1p5_frames():
    loop = LoopModel(RATE_HZ, delay_frames=1.5)
    # Phase -pi/2 - pi f (T + 2 tau) reaches -pi at f_c = 1/(2 (T + 2 tau)) = 1/(8T).
    assert nyquist_crossover_hz(loop) == pytest.approx(RATE_HZ / 8, rel=1e-9)
    x = np.pi / 8
    g_closed_form = 2 * np.sin(x) / (np.sin(x) / x) ** 2
    assert max_integrator_gain_nyquist(loop) == pytest.approx(g_closed_form, rel=1e-9)
    assert g_closed_form == pytest.approx(0.80595, abs=1e-5)
    # Independent of the rate: it is a statement in frames.
    assert max_integrator_gain_nyquist(LoopModel(1000.0)) == pytest.approx(g_closed_form)


def test_discrete_pole_limit_for_1p5_frames():
    loop = LoopModel(RATE_HZ, delay_frames=1.5)
    # M_k = (c_{k-2} + c_{k-3})/2: characteristic z^3 - z^2 + g/2 (z + 1), whose
    # roots reach |z| = 1 at g = 2 (sqrt 2 - 1).
    np.testing.assert_allclose(loop.discrete_plant(), [0, 0, 0.5, 0.5])
    g_limit = 2 * (np.sqrt(2) - 1)
    assert max_integrator_gain_discrete(loop) == pytest.approx(g_limit, rel=1e-9)
    assert is_stable(loop, [0.99 * g_limit], [1.0])
    assert not is_stable(loop, [1.01 * g_limit], [1.0])
    poles = closed_loop_poles(loop, [0.5], [1.0])
    np.testing.assert_allclose(np.sort_complex(poles),
                               np.sort_complex(np.roots([1, -1, 0.25, 0.25])))
    assert max_integrator_gain(loop) == pytest.approx(max_integrator_gain_nyquist(loop))


def test_zero_delay_integrator_limit_is_two():
    # Without pure delay the sampled loop is M_k = c_{k-1}: pole 1 - g, stable for g < 2.
    assert max_integrator_gain_discrete(LoopModel(RATE_HZ, delay_frames=0.0)) == \
        pytest.approx(2.0, rel=1e-9)


def _measured_impulse_response(loop: LoopModel, a, b, frames: int) -> np.ndarray:
    """The measurement the sampled loop makes after one unit of measurement noise at frame 0,
    from the time-domain recursion and the plant (no polynomial algebra)."""
    plant, bank = loop.discrete_plant(), ArmaBank(np.atleast_2d(a), np.atleast_2d(b))
    commands, measured = np.zeros(frames), np.zeros(frames)
    for k in range(frames):
        measured[k] = (k == 0) - sum(plant[j] * commands[k - j] for j in range(1, plant.size) if k >= j)
        commands[k] = bank.update(measured[k:k + 1])[0]
    return measured


@pytest.mark.parametrize("rate_hz,delay_frames,a,b", [(100.0, 1.5, [0.4], [1.0]), (1000.0, 1.5, [0.7], [1.0]),
                                                      (100.0, 1.0, [0.6, -0.3, 0.1], [0.5, 0.2]),
                                                      (1000.0, 2.3, [0.2, 0.05], [1.2, -0.25]),
                                                      # trailing zero coefficients (an LQG's recursion can end
                                                      # in one): the characteristic polynomial is trimmed
                                                      (1000.0, 1.5, [0.3, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]),
                                                      (100.0, 1.5, [0.3, 0.1], [0.9, 0.0, 0.0])])
def test_measurement_noise_gain_is_the_energy_of_the_loop_s_response_to_one_noise_sample(rate_hz, delay_frames, a, b):
    loop = LoopModel(rate_hz, delay_frames)
    response = _measured_impulse_response(loop, a, b, 5000)
    assert abs(response[-100:]).max() < 1e-12       # settled: the sum below is the whole energy
    assert measurement_noise_gain(loop, a, b) == pytest.approx(np.sum(response ** 2), rel=1e-9)


def test_measurement_noise_gain_closed_forms_and_an_unstable_loop():
    # No delay, an integrator: M_k = (1 - g) M_{k-1} + n_k - n_{k-1}, variance 2 / (2 - g).
    loop = LoopModel(RATE_HZ, delay_frames=0.0)
    for g in (0.1, 0.5, 1.5):
        assert measurement_noise_gain(loop, [g], [1.0]) == pytest.approx(2.0 / (2.0 - g), rel=1e-9)
    assert measurement_noise_gain(loop, [0.0], [1.0]) == 1.0        # open: the noise as it is
    with pytest.raises(ValueError, match="not stable"):
        measurement_noise_gain(LoopModel(RATE_HZ, 1.5), [1.5], [1.0])


def _fit_gain_phase(signal, omega):
    k = np.arange(signal.size)
    basis = np.column_stack([np.cos(omega * k), np.sin(omega * k), np.ones_like(k, dtype=float)])
    c, s, _ = np.linalg.lstsq(basis, signal, rcond=None)[0]
    return c - 1j * s


@pytest.mark.parametrize("a,b", [([0.4], [1.0]), ([0.6, -0.3, 0.1], [0.5, 0.2])])
def test_time_domain_controller_matches_transfer_function(a, b):
    f_hz = np.array([2.0, 11.0, 31.0])
    bank = ArmaBank(np.tile(a, (3, 1)), np.tile(b, (3, 1)))
    frames = 4000
    k = np.arange(frames)
    omega = 2 * np.pi * f_hz * T_S
    measurements = np.cos(np.outer(k, omega))
    commands = np.array([bank.update(m) for m in measurements])
    expected = controller_tf(f_hz, T_S, a, b)
    for i in range(3):
        # Skip the transient; the integrator's DC offset is absorbed by the fit.
        response = _fit_gain_phase(commands[1000:, i], omega[i]) \
            * np.exp(-1j * omega[i] * 1000)
        assert abs(response) == pytest.approx(abs(expected[i]), rel=1e-6)
        assert np.angle(response / expected[i]) == pytest.approx(0.0, abs=1e-6)
    bank.reset()
    out = np.array([bank.update(m) for m in measurements[:50]])
    ref = lfilter(a, np.concatenate([[1.0], -np.asarray(b)]), measurements[:50, 0])
    np.testing.assert_allclose(out[:, 0], ref, rtol=1e-12, atol=1e-14)


def test_integrator_bank_and_validation():
    bank = IntegratorBank([0.5, 0.1], leak=0.01)
    np.testing.assert_allclose(bank.update([1.0, 2.0]), [0.5, 0.2])
    np.testing.assert_allclose(bank.update([0.0, 0.0]), [0.495, 0.198])
    with pytest.raises(ValueError, match="mode 1: gain"):
        IntegratorBank([0.5, -0.1])
    with pytest.raises(ValueError, match="mode 0: leak"):
        IntegratorBank([0.5], leak=1.0)
    with pytest.raises(ValueError, match="mode 1: coefficient a1 is nan"):
        ArmaBank([[0.5, 0.0], [0.5, np.nan]], [[1.0], [1.0]])
    with pytest.raises(ValueError, match="mode 0: coefficients b = .*outside the unit circle"):
        ArmaBank([[0.5]], [[1.5]])
    with pytest.raises(ValueError, match="mode 0: .*closed loop unstable"):
        IntegratorBank([0.9], loop=LoopModel(RATE_HZ))
    IntegratorBank([0.8], loop=LoopModel(RATE_HZ))
    with pytest.raises(ValueError, match="shape"):
        bank.update([1.0])
    for bad in ([1.0, np.inf], [np.nan, 0.0], [-np.inf, np.inf]):
        history = (bank._measurements.copy(), bank._commands.copy())
        with pytest.raises(ValueError, match="non-finite values at modes"):
            bank.update(bad)
        # A refused measurement leaves the histories as they were.
        np.testing.assert_array_equal(bank._measurements, history[0])
        np.testing.assert_array_equal(bank._commands, history[1])
    # Finite values whose sum overflows are measurements still (the check sums first).
    huge = IntegratorBank([1e-300, 1e-300])
    np.testing.assert_allclose(huge.update([1.7e308, 1.7e308]), [1.7e8, 1.7e8])
    with pytest.raises(ValueError, match="delay_frames"):
        LoopModel(100.0, delay_frames=-1)


@pytest.mark.parametrize("samples", [3, 5, 8])
def test_the_stable_delay_of_an_integrator_is_the_closed_form_boundary(samples):
    """An integrator ``g / (1 - x)`` behind a pure delay of N samples (``x^N``) is marginal at
    ``g = 2 sin(pi / (2 (2N - 1)))``: with that gain the loop of 1.5 frames goes unstable at
    ``delay_frames = N - 1``, where the sampled plant is ``x^N``."""
    gain = 2 * np.sin(np.pi / (2 * (2 * samples - 1)))
    assert stable_delay_frames(LoopModel(1000.0, 1.5), [gain], [1.0], 12.0) == pytest.approx(samples - 1, abs=1e-5)


def test_the_stable_delay_bounds_the_stable_delays_and_is_searched_only_as_far_as_asked():
    loop = LoopModel(1000.0, 1.5)
    a, b = [0.296], [1.0]
    delay = stable_delay_frames(loop, a, b, 10.0)
    # Stable on a fine grid up to it, unstable just past it: an independent scan of the poles.
    assert all(pole_radius(LoopModel(1000.0, d), a, b) < 1 for d in np.linspace(1.5, delay - 1e-4, 300))
    assert pole_radius(LoopModel(1000.0, delay + 1e-4), a, b) > 1
    assert 4 < delay < 5
    assert stable_delay_frames(loop, a, b, 3.0) == np.inf          # 1.5 .. 4.5 frames: all stable
    assert stable_delay_frames(loop, [0.0], [0.0], 10.0) == np.inf  # an uncontrolled mode
    with pytest.raises(ValueError, match="unstable at its own delay"):
        stable_delay_frames(LoopModel(1000.0, 6.0), a, b, 10.0)
    with pytest.raises(ValueError, match="search_frames"):
        stable_delay_frames(loop, a, b, 0.0)


def test_a_bank_s_stable_delay_is_its_least_stable_mode_s_and_travels_with_it(monkeypatch):
    import pickle

    from eclips_rtc import controllers
    loop = LoopModel(1000.0, 1.5)
    bank = ArmaBank([[0.05], [0.296], [0.0]], [[1.0], [1.0], [0.0]], loop=loop)
    expected = stable_delay_frames(loop, [0.296], [1.0], 10.0)
    assert bank.stable_delay_frames(10.0) == expected
    # Computed where the bank is made (a learner's worker), then pickled to the RTC with it:
    # the RTC's frame callback does not search again.
    restored = pickle.loads(pickle.dumps(bank))
    monkeypatch.setattr(controllers, "stable_delay_frames", lambda *args: pytest.fail("searched again"))
    assert restored.stable_delay_frames(10.0) == expected
    with pytest.raises(ValueError, match="without a loop"):
        ArmaBank([[0.3]], [[1.0]]).stable_delay_frames(10.0)
