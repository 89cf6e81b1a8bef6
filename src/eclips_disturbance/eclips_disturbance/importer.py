"""Import a user's OPD time series (FITS cube, .npy, .npz) into an OPD bag.

The input is a (T, N, N) cube of OPD maps covering the telescope's 15 m
circumscribed diameter, in metres or nanometres. It is resampled onto the
project's LUVOIR-A pupil grid (bilinear, normalised by the resampled input
mask so that the zeros outside the input pupil do not leak into its edge),
set to zero outside the project's pupil mask, analysed by PCA, and written as
a bag (`bags.write_opd_bag`) with its basis. NaNs outside the input pupil are
set to 0; NaNs inside are refused. Any error leaves no bag behind.

Example::

    python -m eclips_disturbance.importer lm_sample_b.fits bags/lm_b --rate-hz 400 --units m
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import scipy.ndimage
from astropy.io import fits

from . import bags
from .pca import pca
from .pupil import DEFAULT_GRID_SIZE_PX, make_luvoir_a_pupil

UNITS_TO_M = {"m": 1.0, "nm": 1e-9}
DEFAULT_NUM_MODES = 100
_FITS_SUFFIXES = (".fits", ".fit", ".fts", ".fits.gz")


class _PupilFrames:
    """(T, n, n) frame source built on demand from (T, P) pupil pixels."""

    def __init__(self, pixels: np.ndarray, mask: np.ndarray) -> None:
        self._pixels, self._mask = pixels, mask
        self.ndim = 3
        self.shape = (pixels.shape[0],) + mask.shape

    def __getitem__(self, item: slice) -> np.ndarray:
        rows = self._pixels[item]
        frames = np.zeros((rows.shape[0],) + self._mask.shape)
        frames[:, self._mask] = rows
        return frames


def load_cube(path: str | Path, key: str | None = None) -> np.ndarray:
    """Read a (T, N, N) cube from FITS (first HDU with data), .npy or .npz.

    Raises
    ------
    ValueError
        Unknown file type, missing or ambiguous .npz key.
    """
    path = Path(path)
    name = path.name.lower()
    if name.endswith(_FITS_SUFFIXES):
        with fits.open(path, memmap=False) as hdus:
            data = next((hdu.data for hdu in hdus if hdu.data is not None), None)
        if data is None:
            raise ValueError(f"input {path} holds no FITS image data")
        return np.asarray(data, dtype=np.float64)
    if name.endswith(".npy"):
        return np.load(path, mmap_mode="r", allow_pickle=False)
    if name.endswith(".npz"):
        with np.load(path, allow_pickle=False) as archive:
            if key is None:
                if len(archive.files) != 1:
                    raise ValueError(f"input {path} holds arrays {archive.files}: choose one with --key")
                key = archive.files[0]
            if key not in archive.files:
                raise ValueError(f"--key {key!r} not in {path} (arrays: {archive.files})")
            return archive[key]
    raise ValueError(f"input {path}: unknown file type (expected .fits, .npy or .npz)")


def to_pupil_pixels(cube: np.ndarray, scale_to_m: float, input_mask: np.ndarray | None,
                    grid_size_px: int) -> tuple[np.ndarray, np.ndarray]:
    """Validate and resample a cube to the project pupil.

    Parameters
    ----------
    cube : ndarray, shape (T, N, N)
        OPD maps in the input units.
    scale_to_m : float
        Metres per input unit.
    input_mask : ndarray, shape (N, N), optional
        Input pupil (non-zero = inside); default: pixels finite in every frame
        and non-zero in at least one.
    grid_size_px : int
        Pixels across the project grid.

    Returns
    -------
    pixels_m : ndarray, shape (T, P)
        OPD of the project pupil pixels [m].
    mask : ndarray of bool, shape (grid_size_px, grid_size_px)
    """
    if cube.ndim != 3:
        raise ValueError(f"input must be a (T, N, N) cube, got rank {cube.ndim} (shape {cube.shape})")
    num_frames, rows, cols = cube.shape
    if rows != cols:
        raise ValueError(f"input frames must be square, got {rows} x {cols}")
    if num_frames < 2:
        raise ValueError(f"input must hold at least 2 frames, got {num_frames}")
    finite = np.isfinite(cube)
    if input_mask is None:
        inside = finite.all(axis=0) & np.any(np.where(finite, cube, 0) != 0, axis=0)
    else:
        if input_mask.shape != (rows, cols):
            raise ValueError(f"mask shape {input_mask.shape} does not match frames {(rows, cols)}")
        inside = np.asarray(input_mask) > 0.5
        bad = ~finite[:, inside]
        if bad.any():
            frame = int(np.nonzero(bad.any(axis=1))[0][0])
            raise ValueError(f"input has {int(bad.sum())} NaN/inf values inside the pupil "
                             f"(first in frame {frame})")
    if not inside.any():
        raise ValueError("input pupil is empty: no pixel is finite and non-zero")
    pupil = make_luvoir_a_pupil(grid_size_px)
    mask = pupil.mask
    pixels_m = np.empty((num_frames, int(mask.sum())))
    weight = inside.astype(np.float64)
    if rows != grid_size_px:
        zoom = grid_size_px / rows
        resampled_weight = scipy.ndimage.zoom(weight, zoom, order=1)
        covered = resampled_weight[mask] > 1e-6
        if not covered.all():
            raise ValueError(f"input pupil misses {int((~covered).sum())} pixels of the project pupil")
    for k in range(num_frames):
        frame = np.where(inside, cube[k], 0.0) * scale_to_m
        if rows != grid_size_px:
            frame = scipy.ndimage.zoom(frame, zoom, order=1) / np.maximum(resampled_weight, 1e-6)
        pixels_m[k] = frame[mask]
    return pixels_m, mask


def import_series(input_path: str | Path, output_path: str | Path, rate_hz: float, units: str,
                  mask_path: str | Path | None = None, key: str | None = None,
                  grid_size_px: int = DEFAULT_GRID_SIZE_PX, num_modes: int = DEFAULT_NUM_MODES,
                  basis_id: str | None = None, msg_dir: str | Path | None = None,
                  progress: bool = False) -> Path:
    """Turn a user's series into an OPD bag with its PCA basis.

    Parameters
    ----------
    input_path : path
        FITS, .npy or .npz cube (T, N, N).
    output_path : path
        Bag directory to create.
    rate_hz : float
        Frame rate of the series.
    units : {"m", "nm"}
        Units of the input values.
    mask_path : path, optional
        (N, N) input pupil mask (.npy or FITS).
    key : str, optional
        Array name inside an .npz.
    grid_size_px : int
        Project grid to resample to.
    num_modes : int
        Principal components kept in the stored basis.
    basis_id : str, optional
        Default ``<input stem>_pca``.
    msg_dir : path, optional
        See `bags.find_msg_dir`.
    progress : bool
        Show progress bars.

    Returns
    -------
    Path
    """
    if units not in UNITS_TO_M:
        raise ValueError(f"units must be one of {sorted(UNITS_TO_M)}, got {units!r}")
    if rate_hz is None or not rate_hz > 0:
        raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
    output_path = Path(output_path)
    if output_path.exists():
        raise FileExistsError(f"output {output_path} exists already")
    cube = load_cube(input_path, key)
    input_mask = None if mask_path is None else load_cube_mask(mask_path)
    pixels_m, mask = to_pupil_pixels(cube, UNITS_TO_M[units], input_mask, grid_size_px)
    pupil = make_luvoir_a_pupil(grid_size_px)
    frames = _PupilFrames(pixels_m, mask)
    basis = pca(pixels_m, mask, rate_hz, num_modes=min(num_modes, *pixels_m.shape),
                basis_id=basis_id or f"{Path(input_path).name.split('.')[0]}_pca",
                pupil_id=pupil.pupil_id)
    return bags.write_opd_bag(output_path, frames, rate_hz=rate_hz,
                              pixel_scale_m=pupil.pixel_scale_m, pupil_id=pupil.pupil_id,
                              basis=basis, msg_dir=msg_dir, progress=progress)


def load_cube_mask(path: str | Path) -> np.ndarray:
    """Read an (N, N) mask file (.npy or FITS)."""
    mask = load_cube(path) if not str(path).lower().endswith(".npy") else np.load(path)
    if mask.ndim != 2:
        raise ValueError(f"mask {path} must be 2-D, got shape {mask.shape}")
    return np.asarray(mask, dtype=np.float64)


def main(argv: list[str] | None = None) -> int:
    """Command line entry point; returns the exit status."""
    parser = argparse.ArgumentParser(
        description="Import an OPD time series (FITS, .npy, .npz; T x N x N) into an OPD bag.")
    parser.add_argument("input", type=Path, help="FITS, .npy or .npz cube (T, N, N)")
    parser.add_argument("output", type=Path, help="bag directory to create")
    parser.add_argument("--rate-hz", type=float, required=True, help="frame rate of the series")
    parser.add_argument("--units", required=True, choices=sorted(UNITS_TO_M), help="input units")
    parser.add_argument("--mask", type=Path, help="(N, N) input pupil mask (.npy or FITS)")
    parser.add_argument("--key", help="array name inside an .npz")
    parser.add_argument("--grid-size-px", type=int, default=DEFAULT_GRID_SIZE_PX)
    parser.add_argument("--num-modes", type=int, default=DEFAULT_NUM_MODES)
    parser.add_argument("--basis-id")
    parser.add_argument("--msg-dir", type=Path, help="eclips_msgs .msg folder (default: ament index)")
    args = parser.parse_args(argv)
    try:
        path = import_series(args.input, args.output, args.rate_hz, args.units, args.mask,
                             args.key, args.grid_size_px, args.num_modes, args.basis_id,
                             args.msg_dir, progress=True)
    except (ValueError, FileExistsError, FileNotFoundError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
