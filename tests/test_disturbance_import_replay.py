"""Importer (FITS, .npy, .npz), default-bag command and replay at the loop rate."""
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from astropy.io import fits

from eclips_disturbance import bags, cli, importer, pca, replay, synthetic

MSG_DIR = Path(__file__).resolve().parents[1] / "src" / "eclips_msgs" / "msg"
GRID_PX = 32


@pytest.fixture(scope="module")
def short_series():
    return synthetic.generate_sample("B", duration_s=0.05, grid_size_px=GRID_PX)


@pytest.fixture(scope="module")
def cube_nm(short_series):
    return short_series.opd_cube_m() * 1e9


def _import(tmp_path, source, *extra):
    return importer.main([str(source), str(tmp_path / "bag"), "--rate-hz", "400", "--units", "nm",
                          "--grid-size-px", str(GRID_PX), "--msg-dir", str(MSG_DIR), *extra])


@pytest.mark.parametrize("suffix", [".npy", ".fits", ".npz"])
def test_import_round_trip_gives_same_frames(tmp_path, cube_nm, suffix):
    source = tmp_path / f"series{suffix}"
    if suffix == ".npy":
        np.save(source, cube_nm)
    elif suffix == ".fits":
        fits.PrimaryHDU(cube_nm).writeto(source)
    else:
        np.savez(source, opd=cube_nm)
    assert _import(tmp_path, source) == 0
    _, frames = bags.read_opd_cube(tmp_path / "bag")
    assert np.array_equal(frames, cube_nm * 1e-9)
    basis = bags.load_basis(tmp_path / "bag")
    assert basis.basis_id == "series_pca"
    assert basis.variance_fraction[:3].sum() > 0.5


def test_import_resamples_to_project_grid(tmp_path):
    fine = synthetic.generate_sample("B", duration_s=0.05, grid_size_px=64)
    np.save(tmp_path / "fine.npy", fine.opd_cube_m())
    assert importer.main([str(tmp_path / "fine.npy"), str(tmp_path / "bag"), "--rate-hz", "400",
                          "--units", "m", "--grid-size-px", str(GRID_PX), "--msg-dir", str(MSG_DIR),
                          "--mask", str(tmp_path / "mask.npy")]) == 2  # mask file missing
    np.save(tmp_path / "mask.npy", fine.pupil.mask)
    assert importer.main([str(tmp_path / "fine.npy"), str(tmp_path / "bag"), "--rate-hz", "400",
                          "--units", "m", "--grid-size-px", str(GRID_PX), "--msg-dir", str(MSG_DIR),
                          "--mask", str(tmp_path / "mask.npy")]) == 0
    _, frames = bags.read_opd_cube(tmp_path / "bag")
    assert frames.shape == (20, GRID_PX, GRID_PX)
    coarse_mask = synthetic.generate_sample("B", duration_s=0.05, grid_size_px=GRID_PX).pupil.mask
    assert np.all(frames[:, ~coarse_mask] == 0)
    rms_in = np.sqrt(np.mean(fine.opd_cube_m()[:, fine.pupil.mask] ** 2))
    rms_out = np.sqrt(np.mean(frames[:, coarse_mask] ** 2))
    assert rms_out == pytest.approx(rms_in, rel=0.15)


def test_nans_outside_pupil_set_to_zero_inside_refused(tmp_path, cube_nm, short_series, capsys):
    mask = short_series.pupil.mask
    np.save(tmp_path / "mask.npy", mask)
    outside = cube_nm.copy()
    outside[:, ~mask] = np.nan
    np.save(tmp_path / "outside.npy", outside)
    assert _import(tmp_path, tmp_path / "outside.npy", "--mask", str(tmp_path / "mask.npy")) == 0
    _, frames = bags.read_opd_cube(tmp_path / "bag")
    assert np.array_equal(frames, cube_nm * 1e-9)

    inside = cube_nm.copy()
    inside[4, GRID_PX // 2, GRID_PX // 2 + 3] = np.nan
    np.save(tmp_path / "inside.npy", inside)
    target = tmp_path / "bag2"
    code = importer.main([str(tmp_path / "inside.npy"), str(target), "--rate-hz", "400",
                          "--units", "nm", "--grid-size-px", str(GRID_PX), "--msg-dir", str(MSG_DIR),
                          "--mask", str(tmp_path / "mask.npy")])
    assert code == 2
    assert "NaN" in capsys.readouterr().err
    assert not target.exists()


@pytest.mark.parametrize("array, args, word", [
    (np.zeros((4, 8)), ["--rate-hz", "400", "--units", "nm"], "rank"),
    (np.ones((4, 8, 6)), ["--rate-hz", "400", "--units", "nm"], "square"),
    (np.ones((4, 32, 32)), ["--rate-hz", "-1", "--units", "nm"], "rate_hz"),
])
def test_malformed_inputs_refused(tmp_path, capsys, array, args, word):
    np.save(tmp_path / "x.npy", array)
    code = importer.main([str(tmp_path / "x.npy"), str(tmp_path / "bag"), "--grid-size-px",
                          str(GRID_PX), "--msg-dir", str(MSG_DIR), *args])
    assert code == 2
    assert word in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.npy"]


@pytest.mark.parametrize("args, word", [(["--units", "nm"], "--rate-hz"),
                                        (["--rate-hz", "400", "--units", "um"], "--units")])
def test_missing_rate_or_unknown_units_refused(tmp_path, capsys, args, word):
    np.save(tmp_path / "x.npy", np.ones((4, 32, 32)))
    with pytest.raises(SystemExit):
        importer.main([str(tmp_path / "x.npy"), str(tmp_path / "bag"), *args])
    assert word in capsys.readouterr().err


def test_make_bags_writes_then_skips(tmp_path, capsys):
    argv = [str(tmp_path), "--samples", "A", "pistons", "--duration-s", "0.05",
            "--grid-size-px", str(GRID_PX), "--msg-dir", str(MSG_DIR)]
    assert cli.make_bags_main(argv) == 0
    assert bags.bag_message_count(tmp_path / "sample_a") == 20
    assert bags.load_basis(tmp_path / "pistons").basis_id == "pistons_pca"
    capsys.readouterr()
    assert cli.make_bags_main(argv) == 0
    assert capsys.readouterr().out.count("skipped") == 2
    (tmp_path / "sample_a" / "metadata.yaml").unlink()
    assert cli.make_bags_main(argv) == 1
    assert cli.make_bags_main(argv + ["--force"]) == 0
    assert bags.bag_message_count(tmp_path / "sample_a") == 20


def test_bags_of_other_low_frequency_settings_are_named_apart_and_never_reused(tmp_path, capsys):
    """A hostile user: other settings into the same folder, a bag renamed into a
    default one's place, a changed grid; each refused by name, none reused."""
    argv = [str(tmp_path), "--samples", "B", "pistons", "--duration-s", "0.05",
            "--grid-size-px", str(GRID_PX), "--msg-dir", str(MSG_DIR)]
    assert cli.make_bags_main(argv) == 0
    assert cli.make_bags_main(argv + ["--knee-hz", "30"]) == 0
    assert cli.make_bags_main(argv + ["--no-low-frequency-line"]) == 0
    out = capsys.readouterr().out
    # The pistons do not depend on these settings: written once, then kept.
    assert out.count("pistons: present and valid, skipped") == 2
    assert bags.load_basis(tmp_path / "sample_b").basis_id == "sample_b_pca"
    assert bags.load_basis(tmp_path / "sample_b_knee30hz").basis_id == "sample_b_knee30hz_pca"
    assert bags.load_basis(tmp_path / "sample_b_knee1hz_no_lf_line").basis_id == "sample_b_knee1hz_no_lf_line_pca"
    # 30 Hz: the knee must fall among the 20 Hz bins of a 0.05 s series to change it.
    default_cube = bags.read_opd_cube(tmp_path / "sample_b")[1]
    assert not np.array_equal(default_cube, bags.read_opd_cube(tmp_path / "sample_b_knee30hz")[1])

    shutil.rmtree(tmp_path / "sample_b")
    shutil.copytree(tmp_path / "sample_b_knee30hz", tmp_path / "sample_b")
    assert cli.make_bags_main(argv) == 1
    assert "holds basis 'sample_b_knee30hz_pca', not 'sample_b_pca'" in capsys.readouterr().err
    with pytest.raises(FileExistsError, match="sample_b_knee30hz_pca"):
        cli.write_sample_bag(tmp_path, "B", duration_s=0.05, grid_size_px=GRID_PX, msg_dir=MSG_DIR)
    with pytest.raises(FileExistsError, match="px grid"):
        cli.write_sample_bag(tmp_path, "B", duration_s=0.05, grid_size_px=16, msg_dir=MSG_DIR, knee_hz=30.0)
    assert cli.make_bags_main(argv + ["--force"]) == 0
    assert np.array_equal(bags.read_opd_cube(tmp_path / "sample_b")[1], default_cube)


def test_a_bag_of_an_older_generator_is_rewritten_and_one_of_another_seed_refused(tmp_path, capsys, monkeypatch):
    """A user upgrading keeps bags/ from a version whose generator made other series: those
    are rewritten (with a message), never replayed as this model's; another seed is refused."""
    argv = [str(tmp_path), "--samples", "B", "--duration-s", "0.05", "--grid-size-px", str(GRID_PX),
            "--msg-dir", str(MSG_DIR)]
    assert cli.make_bags_main(argv) == 0
    settings_file = tmp_path / "sample_b" / cli.SETTINGS_FILENAME
    recorded = json.loads(settings_file.read_text())
    assert recorded["generator_version"] == synthetic.GENERATOR_VERSION and recorded["seed"] == synthetic.DEFAULT_SEED
    cube = bags.read_opd_cube(tmp_path / "sample_b")[1]
    # As a previous version left it: no record of how it was made, other frames.
    settings_file.unlink()
    assert cli.make_bags_main(argv) == 0
    captured = capsys.readouterr()
    assert "written by an older generator" in captured.err and "rewriting" in captured.err
    assert "written" in captured.out and captured.err.count("rewriting") == 1
    assert np.array_equal(bags.read_opd_cube(tmp_path / "sample_b")[1], cube)
    # An older recorded version: rewritten too.
    settings_file.write_text(json.dumps(dict(recorded, generator_version=1)))
    assert cli.write_sample_bag(tmp_path, "B", duration_s=0.05, grid_size_px=GRID_PX, msg_dir=MSG_DIR)
    assert json.loads(settings_file.read_text())["generator_version"] == synthetic.GENERATOR_VERSION
    # The record as the same generator version wrote it before its layout changed (aa24241: no tag,
    # the knee and line settings instead): rewritten, not refused for a "tag None".
    capsys.readouterr()
    older = {k: v for k, v in recorded.items() if k != "tag"}
    settings_file.write_text(json.dumps(dict(older, knee_hz=1.0, low_frequency_line=True)))
    assert cli.make_bags_main(argv) == 0
    assert "an older layout" in capsys.readouterr().err
    assert json.loads(settings_file.read_text()) == recorded
    # The current generator's bag is kept as it is.
    assert cli.make_bags_main(argv) == 0
    assert "present and valid, skipped" in capsys.readouterr().out
    # Another seed into the same folder: refused by name, the bag kept.
    assert cli.make_bags_main(argv + ["--seed", "7"]) == 1
    assert "seed 2021, not 7" in capsys.readouterr().err
    assert json.loads(settings_file.read_text())["seed"] == synthetic.DEFAULT_SEED
    settings_file.write_text("{not json")
    with pytest.raises(FileExistsError, match="unreadable synthetic.json"):
        cli.write_sample_bag(tmp_path, "B", duration_s=0.05, grid_size_px=GRID_PX, msg_dir=MSG_DIR)


def test_prepare_run_refuses_a_default_named_bag_of_other_settings(tmp_path):
    from eclips_bringup.prepare import RunSpec, prepare_run
    spec = RunSpec(grid_size_px=GRID_PX, series_duration_s=0.05)
    folder = tmp_path / "bags" / f"{GRID_PX}px_0.05s"
    cli.write_sample_bag(folder, "B", duration_s=0.05, grid_size_px=GRID_PX, msg_dir=MSG_DIR,
                         low_frequency_line=False)
    (folder / "sample_b_knee1hz_no_lf_line").rename(folder / "sample_b")
    with pytest.raises(FileExistsError, match="sample_b_knee1hz_no_lf_line_pca"):
        prepare_run(spec, tmp_path / "run", bags_dir=tmp_path / "bags", cache_dir=tmp_path / "cache")


def test_make_bags_bad_knee_refused(tmp_path, capsys):
    argv = [str(tmp_path), "--samples", "B", "--duration-s", "0.05", "--grid-size-px", str(GRID_PX),
            "--msg-dir", str(MSG_DIR)]
    assert cli.make_bags_main(argv + ["--knee-hz", "0"]) == 2
    assert "knee_hz must be > 0" in capsys.readouterr().err
    assert cli.make_bags_main(argv + ["--knee-hz", "250"]) == 2
    assert "Nyquist" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


@pytest.fixture(scope="module")
def sample_b():
    series = synthetic.generate_sample("B", grid_size_px=GRID_PX)
    return series, pca.pca(series)


@pytest.mark.parametrize("rate_hz, band_hz", [(100.0, (1.0, 45.0)), (1000.0, (1.0, 180.0))])
def test_replay_keeps_modal_psd(sample_b, rate_hz, band_hz):
    """Welch PSDs with the same 2 s segments (same frequency grid), compared
    from 1 Hz to 90 % of the lower Nyquist frequency."""
    series, basis = sample_b
    source = replay.TelescopeSource.from_series(series, rate_hz, basis=basis, mode="once")
    stream = np.stack([source.true_coefficients_m(k) for k in range(source.num_frames)])
    f_src, psd_src = pca.modal_psd(basis.coefficients_m, series.rate_hz, nperseg=800)
    f_out, psd_out = pca.modal_psd(stream, rate_hz, nperseg=int(2 * rate_hz))
    band = (f_src >= band_hz[0]) & (f_src <= band_hz[1])
    at = np.searchsorted(f_out, f_src[band])
    np.testing.assert_allclose(f_out[at], f_src[band])
    ratio = psd_out[:10, at] / psd_src[:10, band]
    assert np.all(np.abs(ratio - 1) < 0.10), np.abs(ratio - 1).max()


def test_replay_frames_and_exposure_average(sample_b):
    series, basis = sample_b
    fast = replay.TelescopeSource.from_series(series, 4000.0)
    # float64: the last check holds the affine map to the map's projection at float64 rounding.
    loop = replay.TelescopeSource.from_series(series, 1000.0, basis=basis, synthesis_dtype="float64")
    # Frames on the series' own samples are the series frames.
    np.testing.assert_allclose(loop.opd_m(5), series.opd_m(2), atol=1e-3 * np.abs(series.opd_m(2)).max())
    # Boxcar over the last 2 ms vs the trapezoid over 4 kHz band-limited samples.
    k = 101
    samples = np.stack([fast.opd_m(4 * k - i) for i in range(9)])
    trapezoid = (samples[0] / 2 + samples[1:-1].sum(axis=0) + samples[-1] / 2) / 8
    averaged = loop.exposure_averaged_opd_m(k, 2e-3)
    assert np.abs(averaged - trapezoid).max() < 0.02 * np.abs(trapezoid).max()
    np.testing.assert_allclose(loop.exposure_averaged_coefficients_m(k, 2e-3),
                               basis.project(averaged), atol=1e-25)


def test_replay_modes_offset_speed(sample_b):
    series, _ = sample_b
    once = replay.TelescopeSource.from_series(series, 400.0, mode="once", offset_s=19.0, synthesis_dtype="float64")
    assert once.num_frames == 400
    np.testing.assert_allclose(once.opd_m(0), series.opd_m(7600), atol=1e-20)
    with pytest.raises(IndexError):
        once.opd_m(400)
    looped = replay.TelescopeSource.from_series(series, 400.0, offset_s=19.0, synthesis_dtype="float64")
    np.testing.assert_allclose(looped.opd_m(400), series.opd_m(0), atol=1e-20)
    double = replay.TelescopeSource.from_series(series, 200.0, speed=2.0)
    assert double.series_time_s(3) == pytest.approx(0.03)
    for kwargs, word in [({"rate_hz": 0}, "rate_hz"), ({"rate_hz": 100, "speed": 0}, "speed"),
                         ({"rate_hz": 100, "mode": "bounce"}, "mode"),
                         ({"rate_hz": 100, "offset_s": 25}, "offset_s"),
                         ({"rate_hz": 100, "synthesis_dtype": "float16"}, "synthesis_dtype")]:
        with pytest.raises(ValueError, match=word):
            replay.TelescopeSource.from_series(series, **kwargs)


def test_replay_from_bag_modal_and_pixel(tmp_path, short_series):
    basis = pca.pca(short_series)
    path = bags.write_opd_bag(tmp_path / "b", short_series, basis=basis, msg_dir=MSG_DIR)
    modal = replay.TelescopeSource.from_bag(path, 400.0, synthesis_dtype="float64")
    np.testing.assert_allclose(modal.opd_m(3), short_series.opd_m(3), atol=1e-24)
    truncated = pca.pca(short_series, num_modes=5)
    path2 = bags.write_opd_bag(tmp_path / "b2", short_series, basis=truncated, msg_dir=MSG_DIR)
    pixel = replay.TelescopeSource.from_bag(path2, 400.0)
    np.testing.assert_allclose(pixel.opd_m(3), short_series.opd_m(3), atol=1e-24)
    np.testing.assert_allclose(pixel.true_coefficients_m(3), truncated.coefficients_m[3], atol=1e-24)
