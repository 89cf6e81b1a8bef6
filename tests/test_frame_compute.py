"""The optimised per-frame paths against the straightforward full-grid formulas."""

import math

import numpy as np
import pytest

from eclips_disturbance.pca import PcaBasis
from eclips_disturbance.pupil import bin_image, make_luvoir_a_pupil
from eclips_disturbance.replay import TelescopeSource, synthesis_rounding_bound_m
from eclips_disturbance.synthetic import generate_sample
from eclips_dm.dm import DeformableMirror, ModalDm
from eclips_dm.state import opd_of_shape, shape_of_command
from eclips_wfs.detector import GAUSSIAN_PHOTON_THRESHOLD_E, ZwfsDetector
from eclips_wfs.sensor import DmHistory, DmTruth, ExposureModel, ModalDmHistory
from eclips_wfs.zwfs import _SERIES_MAX_ABS_RAD, FastZwfs, _sine_and_versine

WAVELENGTH_M = 545e-9


@pytest.fixture(scope="module")
def fast():
    # A synthetic b (the Fourier model is not what is tested): positive inside
    # the pupil, a halo outside, as the dot's diffraction gives.
    pupil = make_luvoir_a_pupil(64)
    p = np.asarray(pupil.amplitude, dtype=float)
    y, x = np.indices(p.shape) - 31.5
    b = 0.45 * np.exp(-(x ** 2 + y ** 2) / 800.0)
    return FastZwfs(p, b, wavelength_m=WAVELENGTH_M)


def full_grid_intensity(model, opd_m):
    """The N'Diaye formula as written, on every pixel."""
    p, b, theta = model.amplitude, model.dot_amplitude, model.phase_step_rad
    phase = 2 * np.pi * opd_m / model.wavelength_m
    return (p ** 2 + 2 * b ** 2 * (1 - np.cos(theta)) + 2 * p * b * np.sin(theta) * np.sin(phase)
            - 2 * p * b * (1 - np.cos(theta)) * np.cos(phase))


def intensity_change(model, opd_m):
    """I - I_flat without cancellation: 2 P b [sin th sin phi + (1 - cos th) 2 sin^2(phi / 2)]."""
    p, b, theta = model.amplitude, model.dot_amplitude, model.phase_step_rad
    phase = 2 * np.pi * opd_m / model.wavelength_m
    return 2 * p * b * (np.sin(theta) * np.sin(phase) + (1 - np.cos(theta)) * 2 * np.sin(phase / 2) ** 2)


@pytest.mark.parametrize("rms_m", [1e-15, 3e-12, 1e-10, 3e-9, 2e-8, 1e-7])
def test_fast_zwfs_equals_full_grid_formula(fast, rms_m):
    """From 1e-8 rad (one series term) to 1 rad (np.sin): I to float64 rounding,
    I - I_flat to 1e-12 of itself, and the unlit pixels exactly the flat value."""
    opd_m = rms_m * np.random.default_rng(0).standard_normal(fast.amplitude.shape)
    got = fast.intensity(opd_m)
    np.testing.assert_allclose(got, full_grid_intensity(fast, opd_m), rtol=0, atol=1e-15)
    change = intensity_change(fast, opd_m)
    lit = fast.lit_pixels
    np.testing.assert_allclose(fast.lit_intensity_change(opd_m), change.ravel()[lit],
                               rtol=0, atol=1e-12 * np.abs(change).max())
    unlit = np.ones(got.size, bool)
    unlit[lit] = False
    np.testing.assert_array_equal(got.ravel()[unlit], full_grid_intensity(fast, opd_m).ravel()[unlit])
    assert np.all(change.ravel()[unlit] == 0)


def test_sine_and_versine_series_at_each_bound():
    """At each series length's largest phase and just past it: sin and 1 - cos to 2 ulp."""
    for bound in _SERIES_MAX_ABS_RAD + (1.0, 3.0):
        phase = bound * np.linspace(-1, 1, 101)
        sine, versine = _sine_and_versine(phase.copy(), np.empty_like(phase))
        np.testing.assert_allclose(sine, np.sin(phase), rtol=4.5e-16, atol=0)
        np.testing.assert_allclose(versine, 2 * np.sin(phase / 2) ** 2, rtol=4.5e-16, atol=0)


def test_bin_image_equals_block_mean():
    image = np.random.default_rng(1).random((3, 64, 64))
    for pixels_across in (8, 32, 64):
        f = 64 // pixels_across
        ref = image.reshape(3, pixels_across, f, pixels_across, f).mean(axis=(-3, -1))
        np.testing.assert_allclose(bin_image(image, pixels_across), ref, rtol=1e-15)


def test_detector_bins_the_lit_change_as_the_full_image(fast):
    opd_m = 5e-12 * np.random.default_rng(2).standard_normal(fast.amplitude.shape)
    for pixels_across in (16, 32):
        detector = ZwfsDetector(fast, pixels_across)
        full = bin_image(full_grid_intensity(fast, opd_m), pixels_across)
        np.testing.assert_allclose(detector.normalized_image(opd_m), full, rtol=0, atol=4e-16)
        # The signal of the image is exact to the image's own rounding (~1e-16 of I ~ 1),
        # 1e-11 of a 5 pm signal: the full-grid formula leaves it a few times that.
        signal = detector.normalized_image(opd_m) - detector.reference_normalized()
        ref_signal = bin_image(intensity_change(fast, opd_m), pixels_across)
        np.testing.assert_allclose(signal, ref_signal, rtol=0, atol=2.3e-16)


def reference_noise(mean_e, read_noise_e, rng):
    """The full-array noise formula of the camera model."""
    bright = mean_e >= GAUSSIAN_PHOTON_THRESHOLD_E
    sigma_e = np.sqrt(np.where(bright, mean_e, 0.0) + read_noise_e ** 2)
    noisy = np.where(bright, mean_e, 0.0) + sigma_e * rng.standard_normal(mean_e.shape)
    dim = (mean_e > 0) & ~bright
    noisy[dim] += rng.poisson(mean_e[dim])
    return noisy


@pytest.mark.parametrize("case", ["all dim", "bright and dark", "dark", "all bright"])
def test_noise_draws_are_the_formula_s(fast, case):
    detector = ZwfsDetector(fast, 32, read_noise_e=1.7)
    mean_e = np.random.default_rng(3).uniform(200, 900, (32, 32))
    if case == "bright and dark":
        mean_e[:4] = 2e5
        mean_e[-3:, :5] = 0
    elif case == "dark":
        mean_e[:] = 0
    elif case == "all bright":  # m_V 0 at 1 kHz: 1.8e5 e- a lit pixel
        mean_e *= 300
    got = detector.add_noise(mean_e, np.random.default_rng([7, 11]))
    np.testing.assert_array_equal(got, reference_noise(mean_e, 1.7, np.random.default_rng([7, 11])))


def test_exposure_noise_is_reproducible_per_frame(fast):
    detector = ZwfsDetector(fast, 32)
    model = ExposureModel(detector, 5.0, 1e-3, seed=4)
    opd_m = 3e-12 * np.random.default_rng(4).standard_normal(fast.amplitude.shape)
    first = model.expose(12, opd_m, 0.012, 0.013).image_e
    model.expose(13, opd_m, 0.012, 0.013)
    np.testing.assert_array_equal(model.expose(12, opd_m, 0.012, 0.013).image_e, first)
    assert not np.array_equal(model.expose(13, opd_m, 0.012, 0.013).image_e, first)
    mean_e = detector.normalized_image(opd_m) * detector.photons_per_pixel(5.0, 1e-3)
    np.testing.assert_array_equal(first, reference_noise(mean_e, 1.0, np.random.default_rng([4, 12])))


def test_dm_mean_and_residual_are_the_weighted_sum():
    rng = np.random.default_rng(5)
    states = [rng.standard_normal((16, 16)) for _ in range(3)]
    history = DmHistory(np.zeros((16, 16)))
    for t_s, state in zip((0.0, 1.25, 1.5), states):
        history.add(t_s, state)
    ref = np.zeros((16, 16))
    for weight, state in ((0.25, states[0]), (0.25, states[1]), (0.5, states[2])):
        ref += weight * state
    np.testing.assert_array_equal(history.mean_opd_m(1.0, 2.0), ref)
    np.testing.assert_array_equal(history.mean_opd_m(-2.0, -1.0), np.zeros((16, 16)))


@pytest.fixture(scope="module")
def basis():
    mask = make_luvoir_a_pupil(32).mask
    rng = np.random.default_rng(6)
    modes = np.where(mask, rng.standard_normal((6,) + mask.shape), 0.0)
    mean = np.where(mask, 1e-9 * rng.standard_normal(mask.shape), 0.0)
    return PcaBasis(modes_m=modes, coefficients_m=1e-9 * rng.standard_normal((50, 6)),
                    variance_fraction=np.full(6, 1 / 6), rate_hz=100.0, basis_id="t", pupil_id="t",
                    mask=mask, mean_opd_m=mean, total_variance_m2=1e-18)


def test_projection_on_mask_pixels_equals_full_grid(basis):
    maps_m = 1e-11 * np.random.default_rng(7).standard_normal((2, 32, 32))
    projector = np.where(basis.mask, basis.modes_m, 0.0).reshape(6, -1).T / basis.mask.sum()
    for remove_mean in (False, True):
        full = (maps_m - (basis.mean_opd_m if remove_mean else 0)).reshape(2, -1) @ projector
        got = basis.project(maps_m, remove_mean=remove_mean)
        np.testing.assert_allclose(got, full, rtol=0, atol=1e-13 * np.abs(full).max())
        np.testing.assert_allclose(basis.project(maps_m, remove_mean, num_modes=3), got[:, :3],
                                   rtol=0, atol=1e-13 * np.abs(full).max())
    assert basis.project(maps_m[0]).shape == (6,)
    with pytest.raises(ValueError, match="num_modes"):
        basis.project(maps_m, num_modes=7)


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_replay_scatters_the_synthesis_into_the_static_map(basis, dtype):
    mean_m = basis.mean_opd_m + 2e-9 * ~basis.mask   # a static map also off the mask
    source = TelescopeSource(basis.coefficients_m, basis.modes_m, basis.mask, mean_m, 100.0, 100.0,
                             synthesis_dtype=dtype)
    for k in (0, 17):
        ref = mean_m.copy()
        ref[basis.mask] += basis.modes_m[:, basis.mask].T.astype(dtype) @ basis.coefficients_m[k].astype(dtype)
        opd_m = source.opd_m(k)
        assert opd_m.dtype == np.float64
        np.testing.assert_array_equal(opd_m, ref)


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_a_float32_synthesis_keeps_every_frame_within_the_rounding_bound(dtype):
    """Every frame of a sample B series, instantaneous and exposure-averaged, against the
    float64 sum of the float64 terms computed exactly enough (long double is not portable:
    math.fsum per pixel on a subset of frames)."""
    series = generate_sample("B", duration_s=0.5, grid_size_px=32)
    source = TelescopeSource.from_series(series, 1000.0, synthesis_dtype=dtype)
    mask = series.pupil.mask
    modes_m = series.modes_m
    pixels = np.flatnonzero(mask)
    worst = 0.0
    for k in range(0, source.num_frames or 500, 25):
        for exposure_s in (0.0, 1e-3):
            c = source.coefficients(k, exposure_s)
            frame_m = source.synthesise(c).reshape(-1)[pixels]
            exact_m = np.array([math.fsum(modes_m.reshape(len(c), -1)[:, p] * c) for p in pixels])
            error_m = np.abs(frame_m - exact_m)
            rounding_m = synthesis_rounding_bound_m(modes_m[:, mask].T, c, dtype)
            # Last term: the float64 rounding of the exact value itself.
            bound_m = rounding_m + np.spacing(np.abs(exact_m))
            assert np.all(error_m <= bound_m), (k, exposure_s, (error_m / bound_m).max())
            worst = max(worst, float((error_m / np.abs(exact_m).max()).max()))
            # The source's worst case covers every frame's bound (its matrix is the rounded one: 1e-6).
            assert rounding_m.max() <= source.synthesis_rounding_m * (1 + 1e-6)
    # The bound is not vacuous: float32 frames do differ from float64 ones, float64 ones barely.
    assert (worst > 1e-9) if dtype == "float32" else (worst < 1e-14)
    # The scale the node holds the bound against: the rms of the frames less the static map.
    frames_m = np.stack([source.synthesise(source.coefficients(k)).reshape(-1)[pixels]
                         for k in range(source.period_frames)])
    np.testing.assert_allclose(source.dynamic_rms_m, np.sqrt(np.mean(frames_m ** 2)), rtol=1e-5)


@pytest.mark.parametrize("dtype", ["float32", "float64"])
@pytest.mark.parametrize("mode", ["loop", "once"])
def test_frames_synthesised_in_blocks_are_within_the_bound_and_do_not_depend_on_the_order(dtype, mode):
    series = generate_sample("B", duration_s=0.1, grid_size_px=32)
    one = TelescopeSource.from_series(series, 1000.0, mode=mode, synthesis_dtype=dtype)
    block = TelescopeSource.from_series(series, 1000.0, mode=mode, synthesis_dtype=dtype, synthesis_block_frames=7)
    # once: 100 frames, the last block of 2; loop: past the period, where the blocks wrap.
    frames = range(one.num_frames or 150)
    pixels = np.flatnonzero(series.pupil.mask)
    for exposure_s in (0.0, 1e-3):
        in_order = [block.frame_opd_m(k, exposure_s) for k in frames]
        for k in np.random.default_rng(2).permutation(len(frames)):
            np.testing.assert_array_equal(block.frame_opd_m(k, exposure_s), in_order[k])
            block.frame_opd_m(k, 1e-3 - exposure_s)   # the other stream's block in between
        for k in frames:
            # Each is within the bound of the exact sum, so the two are within twice of it.
            bound_m = synthesis_rounding_bound_m(block.synthesis_matrix, one.coefficients(k, exposure_s), dtype)
            got_m = in_order[k].reshape(-1)[pixels]
            np.testing.assert_array_less(np.abs(got_m - one.frame_opd_m(k, exposure_s).reshape(-1)[pixels]),
                                         2 * bound_m + np.spacing(np.abs(got_m)))
    np.testing.assert_array_equal(block.opd_m(9), block.frame_opd_m(9))
    np.testing.assert_array_equal(block.exposure_averaged_opd_m(9, 1e-3), block.frame_opd_m(9, 1e-3))
    if mode == "once":
        with pytest.raises(IndexError, match="past the end"):
            block.frame_opd_m(one.num_frames)
    for bad in (0, -3, 2.5, "4"):
        with pytest.raises(ValueError, match="synthesis_block_frames"):
            TelescopeSource.from_series(series, 1000.0, synthesis_block_frames=bad)


def test_the_next_block_is_synthesised_ahead_and_equals_the_one_made_on_demand(basis):
    mean_m = basis.mean_opd_m + 2e-9 * ~basis.mask   # a static map also off the mask
    # 50 frames at 100 Hz replayed once: blocks of 8 frames, the last of 2.
    ahead = TelescopeSource(basis.coefficients_m, basis.modes_m, basis.mask, mean_m, 100.0, 100.0,
                            mode="once", synthesis_block_frames=8)
    cold = TelescopeSource(basis.coefficients_m, basis.modes_m, basis.mask, mean_m, 100.0, 100.0,
                           mode="once", synthesis_block_frames=8)
    first = ahead.frame_opd_m(3)
    assert list(ahead._ahead) == [(0.0, 8)]                         # the next block is on its way
    for k in range(ahead.num_frames):
        expected = cold.frame_opd_m(k)
        cold._ahead.clear()                                         # ``cold`` makes every block itself
        np.testing.assert_array_equal(ahead.frame_opd_m(k), expected)
    assert not ahead._ahead                                         # nothing past the end of "once"
    with pytest.raises(ValueError, match="read-only"):
        first[0, 0] = 1.0                                           # readers in the process share it
    # Read out of order, a block not made ahead is made on demand, and the next one started.
    assert np.array_equal(ahead.frame_opd_m(17), cold.frame_opd_m(17))
    assert list(ahead._ahead) == [(0.0, 24)]


@pytest.mark.parametrize("dtype", ["float32", "float64"])
@pytest.mark.parametrize("exposure_s", [0.0, 0.01])
def test_the_telescope_s_projection_on_a_basis_is_the_projection_of_its_map(basis, exposure_s, dtype):
    mean_m = basis.mean_opd_m + 2e-9 * ~basis.mask
    source = TelescopeSource(basis.coefficients_m, basis.modes_m, basis.mask, mean_m, 100.0, 100.0,
                             synthesis_dtype=dtype)
    # Another basis of the same grid: its projection of the static map is not zero.
    rng = np.random.default_rng(8)
    other = PcaBasis(modes_m=np.where(basis.mask, rng.standard_normal((4,) + basis.mask.shape), 0.0),
                     coefficients_m=np.zeros((50, 4)), variance_fraction=np.full(4, 0.25), rate_hz=100.0,
                     basis_id="o", pupil_id="t", mask=basis.mask, mean_opd_m=np.zeros(basis.mask.shape),
                     total_variance_m2=1e-18)
    matrix, offset = source.projection_onto(other)
    for k in (0, 17):
        coefficients = source.coefficients(k, exposure_s)
        expected = other.project(source.synthesise(coefficients), remove_mean=False)
        # The map's rounding, through the projection's weights, plus float64 rounding of the products.
        rounding_m = np.zeros(basis.mask.shape)
        rounding_m[basis.mask] = synthesis_rounding_bound_m(basis.modes_m[:, basis.mask].T, coefficients, dtype)
        abs_modes = PcaBasis(modes_m=np.abs(other.modes_m), coefficients_m=other.coefficients_m,
                             variance_fraction=other.variance_fraction, rate_hz=100.0, basis_id="a",
                             pupil_id="t", mask=other.mask, mean_opd_m=other.mean_opd_m,
                             total_variance_m2=1e-18)
        tolerance_m = abs_modes.project(rounding_m, remove_mean=False) + 1e-13 * np.abs(expected).max()
        assert np.all(np.abs(coefficients @ matrix + offset - expected) <= tolerance_m)
    pixels = TelescopeSource(basis.coefficients_m @ basis.modes_m[:, basis.mask], None, basis.mask, mean_m,
                             100.0, 100.0)
    assert pixels.projection_onto(other) is None        # pixel series: nothing to save
    small = make_luvoir_a_pupil(16).mask
    coarse = PcaBasis(modes_m=np.where(small, 1.0, 0.0)[None], coefficients_m=np.zeros((50, 1)),
                      variance_fraction=np.ones(1), rate_hz=100.0, basis_id="c", pupil_id="c", mask=small,
                      mean_opd_m=np.zeros(small.shape), total_variance_m2=1e-18)
    assert source.projection_onto(coarse) is None       # another grid


def test_dm_opd_is_the_sum_of_fitted_modes(basis):
    mirror = DeformableMirror(make_luvoir_a_pupil(32), 16, stroke_m=1e-6)
    modal = ModalDm(mirror, basis.modes_m[:4])
    command_m = 1e-9 * np.array([1.0, -2.0, 0.5, 3.0])
    shape = shape_of_command(modal, command_m)
    opd_m = opd_of_shape(modal, shape.modal_m, shape.actuators_m)
    assert shape.clipped == 0 and shape.actuators_m is None
    np.testing.assert_allclose(opd_m, np.tensordot(command_m, modal.fitted_opd_m, axes=1),
                               rtol=0, atol=1e-15 * np.abs(opd_m).max())
    big_m = 1e3 * command_m
    actuators_m = modal.actuators_m(big_m)
    shape = shape_of_command(modal, big_m)
    assert shape.clipped == np.count_nonzero(np.abs(actuators_m) > 1e-6) > 0
    np.testing.assert_array_equal(opd_of_shape(modal, shape.modal_m, shape.actuators_m), mirror.opd_m(actuators_m))


def test_the_precision_benchmark_measures_a_modal_bag_and_refuses_a_pixel_one(tmp_path, capsys):
    """benchmarks/bench_synthesis_precision.py on small bags written here."""
    import importlib.util
    from pathlib import Path

    from eclips_disturbance import bags, pca

    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location("bench_synthesis_precision",
                                                  root / "benchmarks" / "bench_synthesis_precision.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    series = generate_sample("B", duration_s=0.05, grid_size_px=32)
    msg_dir = root / "src" / "eclips_msgs" / "msg"
    modal = bags.write_opd_bag(tmp_path / "modal", series, basis=pca.pca(series), msg_dir=msg_dir)
    assert bench.main(["--bag", str(modal), "--frame-step", "7", "--repeats", "1", "--number", "8",
                       "--block-frames", "4"]) == 0
    out = capsys.readouterr().out
    errors = [line for line in out.splitlines() if " of its bound" in line]
    assert [line.split(" against")[0] for line in errors] == ["float32", "float32, blocks of 4"], out
    for line in errors:
        of_bound = float(line.split(" of its bound")[0].rsplit(", ", 1)[1])
        assert 0 < of_bound <= 1, out
    assert [line.rsplit(None, 2)[0] for line in out.splitlines()[-3:]] == ["float64", "float32",
                                                                           "float32, blocks of 4"]
    pixel = bags.write_opd_bag(tmp_path / "pixel", series, basis=pca.pca(series, num_modes=5), msg_dir=msg_dir)
    with pytest.raises(SystemExit) as refused:
        bench.main(["--bag", str(pixel)])
    assert refused.value.code == 2 and "not a modal bag" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        bench.main(["--bag", str(modal), "--frame-step", "0"])


def test_a_dm_state_s_truth_is_its_map_s_projection(basis):
    """Linear in the modal command while no stroke is clipped; the map's own projection when one is."""
    modal_dm = ModalDm(DeformableMirror(make_luvoir_a_pupil(basis.mask.shape[0]), 16, stroke_m=1e-6),
                       basis.modes_m[:4])
    truth = DmTruth(basis, modal_dm.fitted_opd_m)
    command_m = 1e-9 * np.array([1.0, -2.0, 0.5, 3.0])
    shape = shape_of_command(modal_dm, command_m)
    opd_m = opd_of_shape(modal_dm, shape.modal_m, shape.actuators_m)
    expected = basis.project(opd_m, remove_mean=False)
    for actuators_m in (shape.actuators_m, np.zeros(0)):   # None from the DM, empty from a DmState
        np.testing.assert_allclose(truth.of_state(shape.modal_m, actuators_m, opd_m), expected,
                                   rtol=0, atol=1e-9 * np.abs(expected).max())
    clipped = shape_of_command(modal_dm, command_m * 1e4)
    assert clipped.clipped
    clipped_opd_m = opd_of_shape(modal_dm, clipped.modal_m, clipped.actuators_m)
    np.testing.assert_array_equal(truth.of_state(clipped.modal_m, clipped.actuators_m, clipped_opd_m),
                                  basis.project(clipped_opd_m, remove_mean=False))


def test_a_modal_dm_history_s_mean_is_the_weighted_sum_of_its_states_maps(basis):
    """The map of the mean command, plus the clipped states' maps, against each state's map weighted."""
    modal_dm = ModalDm(DeformableMirror(make_luvoir_a_pupil(basis.mask.shape[0]), 16, stroke_m=1e-6),
                       basis.modes_m[:4])
    history = ModalDmHistory(modal_dm)
    commands_m = 1e-9 * np.random.default_rng(8).standard_normal((3, 4))
    commands_m[1] *= 1e4                                  # the second state's strokes clip
    maps = []
    for t_s, command_m in zip((0.0, 1.25, 1.5), commands_m):
        shape = shape_of_command(modal_dm, command_m)
        opd_m = opd_of_shape(modal_dm, shape.modal_m, shape.actuators_m)
        history.add(t_s, shape.modal_m, None if shape.actuators_m is None else opd_m)
        maps.append(opd_m)
    assert shape_of_command(modal_dm, commands_m[1]).clipped
    ref = 0.25 * maps[0] + 0.25 * maps[1] + 0.5 * maps[2]
    mean_m = history.mean_opd_m(1.0, 2.0)
    np.testing.assert_allclose(mean_m, ref, rtol=0, atol=1e-14 * np.abs(ref).max())
    np.testing.assert_allclose(history.mean_opd_m(1.5, 1.6), maps[2], rtol=0, atol=1e-14 * np.abs(maps[2]).max())
    np.testing.assert_array_equal(history.mean_opd_m(-2.0, -1.0), np.zeros(basis.mask.shape))
    mean_m += 1.0                                          # a new array each time: the history is untouched
    np.testing.assert_allclose(history.mean_opd_m(1.0, 2.0), ref, rtol=0, atol=1e-14 * np.abs(ref).max())
    history.discard_before(1.4)
    assert len(history) == 2
    np.testing.assert_allclose(history.mean_opd_m(1.3, 1.7), 0.5 * maps[1] + 0.5 * maps[2],
                               rtol=0, atol=1e-14 * np.abs(ref).max())
    with pytest.raises(ValueError, match="out of order"):
        history.add(1.0, commands_m[0])
    with pytest.raises(ValueError, match="4 modes"):
        history.add(2.0, np.zeros(5))
    with pytest.raises(ValueError, match="DM OPD shape"):
        history.add(2.0, commands_m[0], np.zeros((8, 8)))
    with pytest.raises(ValueError, match="empty"):
        history.mean_opd_m(2.0, 2.0)
