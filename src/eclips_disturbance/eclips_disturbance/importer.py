"""Import a user's OPD time series (FITS cube, .npy, .npz) into an OPD bag.

The input is a (T, N, N) cube of OPD maps covering the telescope's 15 m
circumscribed diameter, in metres or nanometres. It is resampled onto the
project's LUVOIR-A pupil grid (bilinear, normalised by the resampled input
mask so that the zeros outside the input pupil do not leak into its edge),
set to zero outside the project's pupil mask, analysed by PCA, and written as
a bag (`bags.write_opd_bag`) with its basis. NaNs outside the input pupil are
set to 0; NaNs inside are refused. Any error leaves no bag behind.

Without ``--mask`` the input pupil is every pixel finite and non-zero in at
least one frame: a pixel that is NaN in some frames only is inside, and refused
(it is never zeroed). Also refused, each with what was found: complex or
non-numeric input; an rms OPD over the pupil outside
[``MIN_RMS_OPD_M``, ``MAX_RMS_OPD_M``] in the stated units (a unit mistake);
a series whose working arrays would not fit in ``memory_limit_bytes``.

Example::

    python -m eclips_disturbance.importer lm_sample_b.fits bags/lm_b --rate-hz 400 --units m
"""
from __future__ import annotations

import argparse
import os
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
#: Highest rms OPD accepted [m]. The loop models a coronagraph telescope whose disturbances are
#: pm to nm, and a Zernike WFS linear over a small fraction of a wave; 1 um rms (2 waves at
#: 550 nm) is already no such regime. nm values read as metres give 1e-3 m or more (a 1 pm
#: disturbance is 0.001 "m"), nine decades above the realistic: far past this bound.
MAX_RMS_OPD_M = 1e-6
#: Lowest rms OPD accepted [m]: metres read as nm give 1e-9 of the truth (10 pm becomes 1e-20 m),
#: below anything a telescope or a sensor shows; 1 fm is 1000 times below the smallest (pm) level.
MIN_RMS_OPD_M = 1e-15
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


def memory_limit_bytes() -> int:
    """Memory the import may use: half of this machine's physical memory."""
    return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE") // 2


def check_size(num_values: int, what: str) -> None:
    """Refuse, before allocating, ``num_values`` float64 values above `memory_limit_bytes`.

    Raises
    ------
    ValueError
        With the size needed and the limit.
    """
    needed, limit = 8 * int(num_values), memory_limit_bytes()
    if needed > limit:
        raise ValueError(f"{what} needs {needed / 2**30:.1f} GiB, more than the limit of "
                         f"{limit / 2**30:.1f} GiB (half of this machine's memory): import fewer "
                         "frames at a time or choose a smaller --grid-size-px")


def load_cube(path: str | Path, key: str | None = None) -> np.ndarray:
    """Read a (T, N, N) cube from FITS (first HDU with data), .npy or .npz.

    .npy files are memory-mapped; FITS data are read whole, after their size is
    checked from the header (`check_size`).

    Raises
    ------
    ValueError
        Unknown file type, missing or ambiguous .npz key, FITS data too large.
    """
    path = Path(path)
    name = path.name.lower()
    if name.endswith(_FITS_SUFFIXES):
        with fits.open(path, memmap=False) as hdus:
            hdu = next((h for h in hdus if h.header.get("NAXIS", 0) > 0), None)
            if hdu is None:
                raise ValueError(f"input {path} holds no FITS image data")
            check_size(np.prod(hdu.shape, dtype=np.int64), f"input {path} ({' x '.join(map(str, hdu.shape))})")
            return np.asarray(hdu.data, dtype=np.float64)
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
        Input pupil (non-zero = inside); default: pixels finite and non-zero in
        at least one frame.
    grid_size_px : int
        Pixels across the project grid.

    Returns
    -------
    pixels_m : ndarray, shape (T, P)
        OPD of the project pupil pixels [m].
    mask : ndarray of bool, shape (grid_size_px, grid_size_px)

    Raises
    ------
    ValueError
        Complex or non-numeric values, a cube that is not (T >= 2, N, N), too
        large (`check_size`), NaN/inf inside the input pupil (frame and pixel
        named), or an rms OPD outside [MIN_RMS_OPD_M, MAX_RMS_OPD_M].
    """
    if np.iscomplexobj(cube):
        raise ValueError(f"input holds complex values (dtype {cube.dtype}): an OPD is real; "
                         "give its real part if that is what it is")
    if not (np.issubdtype(cube.dtype, np.floating) or np.issubdtype(cube.dtype, np.integer)):
        raise ValueError(f"input values are not numbers (dtype {cube.dtype})")
    if cube.ndim != 3:
        raise ValueError(f"input must be a (T, N, N) cube, got rank {cube.ndim} (shape {cube.shape})")
    num_frames, rows, cols = cube.shape
    if rows != cols:
        raise ValueError(f"input frames must be square, got {rows} x {cols}")
    if num_frames < 2:
        raise ValueError(f"input must hold at least 2 frames, got {num_frames}")
    pupil = make_luvoir_a_pupil(grid_size_px)
    mask = pupil.mask
    # The pupil pixels, and the copy the PCA makes of them.
    check_size(2 * num_frames * int(mask.sum()),
               f"a series of {num_frames} frames on {int(mask.sum())} pupil pixels")
    if input_mask is None:
        inside = np.zeros((rows, cols), dtype=bool)
        for frame in cube:
            inside |= np.isfinite(frame) & (np.nan_to_num(frame) != 0)
    else:
        if input_mask.shape != (rows, cols):
            raise ValueError(f"mask shape {input_mask.shape} does not match frames {(rows, cols)}")
        inside = np.asarray(input_mask) > 0.5
    if not inside.any():
        raise ValueError("input pupil is empty: no pixel is finite and non-zero")
    pixels_m = np.empty((num_frames, int(mask.sum())))
    weight = inside.astype(np.float64)
    if rows != grid_size_px:
        zoom = grid_size_px / rows
        resampled_weight = scipy.ndimage.zoom(weight, zoom, order=1)
        covered = resampled_weight[mask] > 1e-6
        if not covered.all():
            raise ValueError(f"input pupil misses {int((~covered).sum())} pixels of the project pupil")
    sum_squares_m2 = 0.0
    for k in range(num_frames):
        bad = inside & ~np.isfinite(cube[k])
        if bad.any():
            row, col = (int(i) for i in np.argwhere(bad)[0])
            raise ValueError(f"input has {int(bad.sum())} NaN/inf values inside the pupil in frame {k} "
                             f"(first at pixel row {row}, column {col}); NaNs are accepted only outside it")
        frame = np.where(inside, cube[k], 0.0) * scale_to_m
        sum_squares_m2 += float(np.sum(frame[inside] ** 2))
        if rows != grid_size_px:
            frame = scipy.ndimage.zoom(frame, zoom, order=1) / np.maximum(resampled_weight, 1e-6)
        pixels_m[k] = frame[mask]
    rms_m = np.sqrt(sum_squares_m2 / (num_frames * int(inside.sum())))
    if not MIN_RMS_OPD_M <= rms_m <= MAX_RMS_OPD_M:
        raise ValueError(f"input rms OPD over the pupil is {rms_m:.3g} m with the stated units, outside "
                         f"[{MIN_RMS_OPD_M:g}, {MAX_RMS_OPD_M:g}] m that a coronagraph telescope's "
                         "disturbance can have: check --units (nm values read as m, or m as nm)")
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
