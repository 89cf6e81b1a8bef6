"""Learned controllers, ROS-free: POL telemetry, the fits, their ARMA form, the swap and the online learner.

The loop here is the sampled loop of ``transfer.py`` in the modal domain (the plant
``LoopModel.discrete_plant``, white WFS noise), driven by a synthetic disturbance:
a first-order continuum plus a damped 16.5 Hz line (sample B's PC1 vibration).
"""
from __future__ import annotations

import os
import time

import numpy as np
import pytest
from scipy.signal import lfilter, welch

from eclips_rtc.controllers import ArmaBank, IntegratorBank
from eclips_rtc.learning import (LearningConfig, fit_pol_predictor, identify_vibration_model, learn_controller,
                                 lqg_controller, pol_controller_to_arma)
from eclips_rtc.online import OnlineLearner, Update, fit_and_check
from eclips_rtc.rtc import ModalRtc
from eclips_rtc.telemetry import PolTelemetry
from eclips_rtc.transfer import LoopModel, closed_loop_poles, measurement_noise_gain

LINE_HZ = 16.5


def disturbance_m(rate_hz: float, frames: int, modes: int = 2, seed: int = 0, line_rms_m: float = 1e-11,
                  continuum_rms_m: float = 1e-11) -> np.ndarray:
    """(frames, modes): AR(1) continuum (knee ~1.6 Hz) + a lightly damped line at LINE_HZ."""
    rng = np.random.default_rng(seed)
    rho = np.exp(-2 * np.pi * 1.6 / rate_hz)
    continuum = lfilter([1.0], [1.0, -rho], rng.standard_normal((frames, modes)), axis=0)
    r = np.exp(-2 * np.pi * 0.005 * LINE_HZ / rate_hz)
    line = lfilter([1.0], [1.0, -2 * r * np.cos(2 * np.pi * LINE_HZ / rate_hz), r ** 2],
                   rng.standard_normal((frames, modes)), axis=0)
    return (continuum_rms_m * continuum / continuum.std(0) + line_rms_m * line / line.std(0))


def run_loop(bank: ArmaBank, loop: LoopModel, phi_m: np.ndarray, noise_rms_m: float, seed: int = 1,
             telemetry: PolTelemetry | None = None) -> np.ndarray:
    """Frame residuals (frames, K) of the sampled loop under ``bank``."""
    p = loop.discrete_plant()
    rng = np.random.default_rng(seed)
    frames, k_modes = phi_m.shape
    commands = np.zeros((frames, k_modes))
    residual = np.zeros_like(phi_m)
    for k in range(frames):
        dm = sum(p[j] * commands[k - j] for j in range(1, p.size) if k >= j)
        residual[k] = phi_m[k] - dm
        measurement = residual[k] + noise_rms_m * rng.standard_normal(k_modes)
        commands[k] = bank.update(measurement)
        if telemetry is not None:
            telemetry.add(measurement, commands[k])
    return residual


def test_pol_is_the_disturbance_plus_the_noise():
    loop = LoopModel(100.0, 1.5)
    phi = disturbance_m(100.0, 600)
    telemetry = PolTelemetry(loop, 2, 600)
    run_loop(IntegratorBank([0.4, 0.4]), loop, phi, noise_rms_m=0.0, telemetry=telemetry)
    np.testing.assert_allclose(telemetry.pol_m(), phi, rtol=0, atol=1e-24)
    # A restart with the DM holding a command: POL counts it as every earlier command.
    telemetry.reset(held_command_m=[2e-12, -1e-12])
    pol = telemetry.add([1e-12, 1e-12], [0.0, 0.0])
    np.testing.assert_allclose(pol, [1e-12 + 2e-12, 1e-12 - 1e-12], atol=1e-27)


def test_pol_controller_as_arma_feeds_the_disturbance_forward():
    """C = H POL is, on M, a recursion whose nominal closed loop has all its poles at 0 (H FIR)."""
    loop = LoopModel(100.0, 1.5)
    h = np.array([[0.9, 0.3, -0.2]])
    a, b = pol_controller_to_arma(h, [[1.0]], loop.discrete_plant())
    np.testing.assert_array_equal(a, h)
    np.testing.assert_allclose(np.abs(closed_loop_poles(loop, a[0], b[0])), 0.0, atol=1e-6)
    with pytest.raises(ValueError, match="direct term"):
        pol_controller_to_arma(h, [[1.0]], [0.5, 0.5])
    with pytest.raises(ValueError, match="monic"):
        pol_controller_to_arma(h, [[2.0]], loop.discrete_plant())


def test_learned_predictor_beats_the_best_integrator():
    loop = LoopModel(100.0, 1.5)
    phi = disturbance_m(100.0, 4000)
    noise = 1e-12
    telemetry = PolTelemetry(loop, 2, 1000)
    run_loop(IntegratorBank([0.3, 0.3]), loop, phi[:1000], noise, telemetry=telemetry)
    a, b = learn_controller(LearningConfig("learned_predictor", 1000, predictor_order=12), telemetry.pol_m(), loop)
    learned = run_loop(ArmaBank(a, b, loop), loop, phi[1000:], noise)[200:].std(0)
    best_integrator = min(run_loop(IntegratorBank([g, g]), loop, phi[1000:], noise)[200:].std(0).sum()
                          for g in np.linspace(0.05, 1.0, 20))
    assert learned.sum() < 0.8 * best_integrator, (learned.sum(), best_integrator)


def test_lqg_cuts_the_line_tenfold_at_1khz():
    loop = LoopModel(1000.0, 1.5)
    phi = disturbance_m(1000.0, 30000, modes=1, line_rms_m=2e-11)
    noise = 2e-13
    telemetry = PolTelemetry(loop, 1, 10000)
    run_loop(IntegratorBank([0.3]), loop, phi[:10000], noise, telemetry=telemetry)
    model = identify_vibration_model(telemetry.pol_m()[:, 0], loop.rate_hz, max_lines=1)
    assert model.lines_hz[0] == pytest.approx(LINE_HZ, abs=0.3)
    a, b = pol_controller_to_arma(*[np.atleast_2d(x) for x in lqg_controller(model, loop)], loop.discrete_plant())
    residual = run_loop(ArmaBank(a, b, loop), loop, phi[10000:], noise)[2000:, 0]
    f, psd_open = welch(phi[12000:, 0], fs=1000.0, nperseg=4096)
    _, psd_closed = welch(residual, fs=1000.0, nperseg=4096)
    at_line = np.argmin(np.abs(f - LINE_HZ))
    assert psd_open[at_line] / psd_closed[at_line] > 10.0
    integrator = run_loop(IntegratorBank([0.3]), loop, phi[10000:], noise)[2000:, 0]
    assert residual.std() < integrator.std()


def test_lqg_commands_do_not_step_within_an_exposure():
    """The frame residual of a 1.5-frame loop cannot see C_k = -C_{k-1}; the exposure's mean square can.

    Without the step term in its cost the regulator filled the commands with a Nyquist
    oscillation several times the correction (sample B, 100 Hz, M_V 4: 15-23 pm rms for 1-3 pm).
    """
    loop = LoopModel(100.0, 1.5)
    rng = np.random.default_rng(7)
    pol = disturbance_m(100.0, 3000, modes=1)[:, 0] + 5e-12 * rng.standard_normal(3000)
    num, den = lqg_controller(identify_vibration_model(pol[:1000], loop.rate_hz, max_lines=2), loop)
    f_hz, psd = welch(lfilter(num, den, pol)[1000:], fs=loop.rate_hz, nperseg=256)
    near_nyquist = psd[f_hz >= 0.4 * loop.rate_hz].sum() / psd.sum()
    assert near_nyquist < 0.05, near_nyquist


def test_lqg_replaces_a_fixed_controller_only_where_clearly_better():
    """Mode 0 (a line, bright): its LQG replaces the fixed integrator. Mode 1 (WFS noise only): no LQG
    is clearly better than its fixed integrator of gain 0 (open), which stays; given its own result
    as the fixed controllers, a fit keeps it all (a tie is not clearly better)."""
    loop = LoopModel(1000.0, 1.5)
    rng = np.random.default_rng(5)
    pol = np.column_stack([disturbance_m(1000.0, 5000, modes=1, line_rms_m=2e-11)[:, 0]
                           + 2e-13 * rng.standard_normal(5000), 1e-11 * rng.standard_normal(5000)])
    config = LearningConfig("lqg", 5000, max_lines=1)
    fixed = IntegratorBank([0.3, 0.0])
    a, b = learn_controller(config, pol, loop, fixed=(fixed.a, fixed.b))
    assert a.shape[1] > 1 and np.any(b[0] != fixed.b[0, 0])
    assert not np.any(a[1]) and b[1].tolist() == [1.0] + [0.0] * (b.shape[1] - 1)
    again_a, again_b = learn_controller(config, pol, loop, fixed=(a, b))
    np.testing.assert_array_equal(again_a, a)
    np.testing.assert_array_equal(again_b, b)
    with pytest.raises(ValueError, match="fixed controllers are for 1 modes"):
        learn_controller(config, pol, loop, fixed=(fixed.a[:1], fixed.b[:1]))


def test_swap_continues_from_the_past_the_new_recursion_would_have_made():
    """A bank swapped in on the loop's POL gives the commands it would have given had it run the loop
    all along; loading the measured past (another controller's) instead does not, for a recursion
    with poles of its own."""
    loop = LoopModel(100.0, 1.5)
    plant = loop.discrete_plant()
    rng = np.random.default_rng(3)
    a, b = rng.normal(0, 0.1, (2, 3)), np.array([[0.5, 0.2, 0.1], [0.4, 0.1, 0.0]])
    pol = rng.normal(size=(40, 2))
    own = PolTelemetry(loop, 2, 50)
    run_loop(ArmaBank(a, b, loop), loop, pol, noise_rms_m=0.0, telemetry=own)
    own_all_along = own.commands_m()
    telemetry = PolTelemetry(loop, 2, 50)
    run_loop(ArmaBank([[0.3], [0.3]], [[1.0], [1.0]]), loop, pol[:30], noise_rms_m=0.0, telemetry=telemetry)
    commands = telemetry.commands_m()
    np.testing.assert_allclose(telemetry.pol_m(), pol[:30], rtol=1e-12, atol=1e-15)
    swapped = ArmaBank(a, b)
    swapped.load_pol_history(telemetry.pol_m(), plant)
    # With the same measurement, the swapped bank's next command is the one of its own run.
    m_own = own.measurements_m()[30]
    np.testing.assert_allclose(swapped.update(m_own), own_all_along[30], rtol=1e-10)
    measured = ArmaBank(a, b)
    measured.load_history(telemetry.measurements_m(), commands)
    assert not np.allclose(measured.update(m_own), own_all_along[30], rtol=1e-3)
    # The settling span is enough: the start from rest is forgotten by then.
    long_pol = rng.normal(size=(3000, 2))
    span = swapped.settling_frames(loop)
    assert swapped.b.shape[1] <= span < 3000
    whole, last = ArmaBank(a, b), ArmaBank(a, b)
    whole.load_pol_history(long_pol, plant)
    last.load_pol_history(long_pol[-span:], plant)
    np.testing.assert_allclose(last.update(m_own), whole.update(m_own), rtol=0, atol=1e-2 * np.abs(a).sum())
    assert IntegratorBank([0.0, 0.0]).settling_frames(loop) == plant.size
    # A bank checked for its loop keeps its poles and noise gains from the check: the same span, and the
    # poles computed again for another loop.
    checked, other = ArmaBank(a, b, loop), LoopModel(loop.rate_hz, 1.0)
    assert checked.settling_frames(loop) == span
    assert checked.settling_frames(other) == ArmaBank(a, b).settling_frames(other)
    assert checked.settling_frames(other) != span
    np.testing.assert_array_equal(checked.noise_gains, [measurement_noise_gain(loop, a[m], b[m]) for m in range(2)])
    assert ArmaBank(a, b).noise_gains is None
    with pytest.raises(ValueError, match="measurements_m must be"):
        swapped.load_history(np.zeros((5, 3)), np.zeros((5, 2)))
    with pytest.raises(ValueError, match="pol_m must be"):
        swapped.load_pol_history(np.zeros((5, 3)), plant)
    with pytest.raises(ValueError, match="non-finite"):
        swapped.load_pol_history(np.full((5, 2), np.nan), plant)


def test_modal_rtc_swap_updates_the_controlled_modes():
    class Calibration:
        num_modes = 2

    rtc = ModalRtc(Calibration(), IntegratorBank([0.3, 0.0]), LoopModel(100.0, 1.5))
    assert rtc.controlled.tolist() == [True, False]
    rtc.swap_controllers(IntegratorBank([0.2, 0.1]), np.zeros((4, 2)))
    assert rtc.controlled.tolist() == [True, True]
    with pytest.raises(ValueError, match="to replace 2"):
        rtc.swap_controllers(IntegratorBank([0.2]), np.zeros((4, 1)))
    # A bank built without the loop's pole check, unstable in it: refused at the swap, and the
    # controllers in use stay whole (the same bank, its controlled modes).
    in_use = rtc.controllers
    with pytest.raises(ValueError, match="not stable"):
        rtc.swap_controllers(IntegratorBank([0.2, 1.5]), np.zeros((4, 2)))
    assert rtc.controllers is in_use and rtc.controlled.tolist() == [True, True]


def unstable_fit(config, pol_m, loop, fit_index, fixed):
    """A fit proposing a gain of 1.5 on every mode (the closed loop at 1.5 frames diverges)."""
    k = pol_m.shape[1]
    try:
        bank = ArmaBank(np.full((k, 1), 1.5), np.ones((k, 1)), loop=loop)
    except ValueError as exc:
        return Update(fit_index, pol_m.shape[0], None, str(exc))
    return Update(fit_index, pol_m.shape[0], bank)


def test_an_unstable_update_is_refused_and_the_schedule_holds():
    loop = LoopModel(100.0, 1.5)
    learner = OnlineLearner(LearningConfig("learned_predictor", 100), loop, update_frames=10, min_frames=30,
                            background=False, fit=unstable_fit)
    telemetry = PolTelemetry(loop, 2, 100)
    outcomes = []
    for k in range(60):
        telemetry.add(np.full(2, 1e-12), np.zeros(2))
        learner.frame(telemetry)
        update = learner.take()
        if update is not None:
            outcomes.append((k, update))
    assert [k for k, _ in outcomes] == [29, 39, 49, 59]
    assert all(u.bank is None and "unstable" in u.refused for _, u in outcomes)
    # learning_max_fits: after two fits the controller in use stays.
    frozen = OnlineLearner(LearningConfig("learned_predictor", 100), loop, update_frames=10, min_frames=30,
                           background=False, fit=unstable_fit, max_fits=2)
    for _ in range(80):
        telemetry.add(np.full(2, 1e-12), np.zeros(2))
        frozen.frame(telemetry)
    assert frozen.fits_started == 2


def test_a_fit_outside_the_delay_margin_is_refused_naming_the_delay():
    loop = LoopModel(100.0, 1.5)
    phi = disturbance_m(100.0, 1000)
    telemetry = PolTelemetry(loop, 2, 1000)
    run_loop(IntegratorBank([0.3, 0.3]), loop, phi, 1e-13, telemetry=telemetry)
    nominal = fit_and_check(LearningConfig("learned_predictor", 1000), telemetry.pol_m(), loop, 1)
    assert nominal.bank is not None, nominal.refused
    # A predictor of a bright star's disturbance is tuned to its delay: 1.5 frames off, it diverges.
    wide = fit_and_check(LearningConfig("learned_predictor", 1000, delay_margin_frames=1.5), telemetry.pol_m(),
                         loop, 2)
    assert wide.bank is None and "frames of delay" in wide.refused, wide.refused
    with pytest.raises(ValueError, match="delay_margin_frames"):
        LearningConfig("lqg", 100, delay_margin_frames=-1.0)


def test_a_fit_brings_its_stable_delay_when_asked_for_it(monkeypatch):
    """The real-time RTC skips frames older than it; the swap, in a frame's callback, must not search."""
    from eclips_rtc import controllers
    from eclips_rtc.controllers import stable_delay_frames
    loop = LoopModel(100.0, 1.5)
    phi = disturbance_m(100.0, 1000)
    telemetry = PolTelemetry(loop, 2, 1000)
    run_loop(IntegratorBank([0.3, 0.3]), loop, phi, 1e-13, telemetry=telemetry)
    update = fit_and_check(LearningConfig("learned_predictor", 1000, stable_delay_search_frames=8.5),
                           telemetry.pol_m(), loop, 1)
    assert update.bank is not None, update.refused
    expected = min(stable_delay_frames(loop, update.bank.a[m], update.bank.b[m], 8.5) for m in range(2))
    monkeypatch.setattr(controllers, "stable_delay_frames", lambda *args: pytest.fail("searched again"))
    assert update.bank.stable_delay_frames(8.5) == expected
    with pytest.raises(ValueError, match="stable_delay_search_frames"):
        LearningConfig("lqg", 100, stable_delay_search_frames=-1.0)


def test_fit_faults_are_refusals_not_crashes():
    loop = LoopModel(100.0, 1.5)
    short = np.zeros((20, 2))
    update = fit_and_check(LearningConfig("learned_predictor", 20, predictor_order=10), short, loop, 1)
    assert update.bank is None and "at least" in update.refused
    nan = np.full((500, 2), np.nan)
    assert "non-finite" in fit_and_check(LearningConfig("lqg", 500), nan, loop, 2).refused
    with pytest.raises(ValueError, match="learned controller kind"):
        LearningConfig("oracle", 100)
    with pytest.raises(ValueError, match="regularisation"):
        fit_pol_predictor(np.ones((200, 1)), loop, 4, -1.0)


def test_background_learner_delivers_from_a_worker_process():
    loop = LoopModel(100.0, 1.5)
    phi = disturbance_m(100.0, 400)
    learner = OnlineLearner(LearningConfig("learned_predictor", 400, predictor_order=8), loop, update_frames=400,
                            min_frames=400, background=True)
    try:
        telemetry = PolTelemetry(loop, 2, 400)
        run_loop(IntegratorBank([0.3, 0.3]), loop, phi, 1e-12, telemetry=telemetry)
        for _ in range(400):
            learner.frame(telemetry)
        assert learner.fits_started == 1
        learner._running.result(timeout=120)
        update = learner.take()
        assert update is not None and update.bank is not None and update.frames_used == 400
        # Telemetry reset while a fit runs: its result is dropped (it is from the old loop).
        for _ in range(400):
            learner.frame(telemetry)
        learner.restart()
        learner._running.result(timeout=120)
        assert learner.take() is None
    finally:
        learner.close()


def slow_fit(config, pol_m, loop, fit_index, fixed):
    """A fit that takes a minute (an LQG's takes seconds beside a loop)."""
    time.sleep(60.0)


def test_closing_the_learner_stops_a_fit_in_progress():
    """The RTC closes its learner as it stops: waiting for a long fit outlasted its stop timeout."""
    loop = LoopModel(100.0, 1.5)
    learner = OnlineLearner(LearningConfig("learned_predictor", 100), loop, update_frames=1, min_frames=1,
                            background=True, fit=slow_fit)
    telemetry = PolTelemetry(loop, 1, 100)
    telemetry.add(np.zeros(1), np.zeros(1))
    worker_pid = learner._worker_pid.result(timeout=60)
    learner.frame(telemetry)
    assert learner.fits_started == 1
    time.sleep(0.5)
    assert not learner._running.done()
    started = time.monotonic()
    learner.close()
    assert time.monotonic() - started < 10.0
    with pytest.raises(ProcessLookupError):
        os.kill(worker_pid, 0)
    update = learner.take()   # the stopped fit is a refusal, never a controller
    assert update.bank is None and "fit worker failed" in update.refused
