"""The importer refuses what it cannot import faithfully, naming it, instead of zeroing or scaling it."""
from pathlib import Path

import numpy as np
import pytest
from astropy.io import fits

from eclips_disturbance import importer, synthetic

MSG_DIR = Path(__file__).resolve().parents[1] / "src" / "eclips_msgs" / "msg"
GRID_PX = 32


@pytest.fixture(scope="module")
def cube_nm():
    return synthetic.generate_sample("B", duration_s=0.05, grid_size_px=GRID_PX).opd_cube_m() * 1e9


def run_import(tmp_path, array, units="nm", name="cube.npy"):
    source = tmp_path / name
    if name.endswith(".fits"):
        fits.PrimaryHDU(array).writeto(source)
    else:
        np.save(source, array)
    return importer.main([str(source), str(tmp_path / "bag"), "--rate-hz", "400", "--units", units,
                          "--grid-size-px", str(GRID_PX), "--msg-dir", str(MSG_DIR)])


def refused(tmp_path, capsys, *args, **kwargs):
    assert run_import(tmp_path, *args, **kwargs) == 2
    assert not (tmp_path / "bag").exists()
    return capsys.readouterr().err


def test_one_nan_inside_the_pupil_without_mask_is_refused_by_frame_and_pixel(tmp_path, capsys, cube_nm):
    cube = cube_nm.copy()
    cube[3, GRID_PX // 2, GRID_PX // 2 + 3] = np.nan
    err = refused(tmp_path, capsys, cube)
    assert f"frame 3 (first at pixel row {GRID_PX // 2}, column {GRID_PX // 2 + 3})" in err


def test_nans_marking_the_outside_in_every_frame_are_accepted(tmp_path, cube_nm):
    cube = cube_nm.copy()
    cube[:, 0, :] = np.nan
    assert run_import(tmp_path, cube) == 0


@pytest.mark.parametrize("units, scale, word", [("m", 1.0, "1e-06"), ("nm", 1e-18, "1e-15")])
def test_impossible_opd_levels_for_the_units_are_refused(tmp_path, capsys, cube_nm, units, scale, word):
    # nm values labelled metres, and metres labelled nm.
    err = refused(tmp_path, capsys, cube_nm * scale, units=units)
    assert "rms OPD" in err and word in err and "--units" in err


def test_complex_input_is_refused(tmp_path, capsys, cube_nm):
    assert "complex" in refused(tmp_path, capsys, cube_nm + 1j * cube_nm)


def test_a_cube_too_large_for_memory_is_refused_up_front(tmp_path, capsys, monkeypatch):
    # 100000 frames, memory-mapped from a sparse file: nothing is read before the size is checked.
    cube = np.lib.format.open_memmap(tmp_path / "big.npy", mode="w+", dtype=np.float32,
                                     shape=(100_000, GRID_PX, GRID_PX))
    del cube
    monkeypatch.setattr(importer, "memory_limit_bytes", lambda: 2**28)
    code = importer.main([str(tmp_path / "big.npy"), str(tmp_path / "bag"), "--rate-hz", "400", "--units", "nm",
                          "--grid-size-px", str(GRID_PX), "--msg-dir", str(MSG_DIR)])
    err = capsys.readouterr().err
    assert code == 2 and "100000 frames" in err and "GiB" in err and "limit of 0.2 GiB" in err


def test_a_fits_cube_too_large_is_refused_from_its_header(tmp_path, capsys, cube_nm, monkeypatch):
    monkeypatch.setattr(importer, "memory_limit_bytes", lambda: cube_nm.nbytes // 2)
    assert "limit" in refused(tmp_path, capsys, cube_nm, name="cube.fits")
