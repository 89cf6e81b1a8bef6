"""The telescope's modal synthesis: float32 against float64, one frame at a time or in blocks; error and time a frame.

Run::

    ./eclips exec python benchmarks/bench_synthesis_precision.py
    ./eclips exec python benchmarks/bench_synthesis_precision.py --frame-step 10 --repeats 50 --block-frames 32

The sample B bag (128 px grid, 40 modes, ``bags/sample_b``) is replayed at 1 kHz
as the telescope node builds it, three ways: float64 and float32 one frame at a
time (one matrix-vector product a frame), and float32 in blocks of
``--block-frames`` frames (one matrix-matrix product a block; default the
node's ``synthesis_block_frames``). For every ``--frame-step``-th frame of the
series, exposure averaged as the node publishes it, each float32 way's map is
compared with the float64 one pixel by pixel: the largest error, against the
a-priori bound gamma_(K+2) sum_i |s_i c_i| of each pixel
(eclips_disturbance.replay), against the frame's rms (its static map left
out), and as phase at the WFS wavelength (Table 1).

Then the time a frame of each way, over runs of consecutive frames, in
alternated batches, the best batch counting: with the matrix in cache (frames
one after the other), and from memory, as in a running loop where the other
nodes' work evicts it between frames (a 64 MB buffer is read between frames,
outside the timed part).
"""
from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # as the nodes run: one BLAS thread

import argparse  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from eclips_common.table1 import RATE_HZ, WAVELENGTH_M  # noqa: E402
from eclips_disturbance.replay import TelescopeSource, synthesis_rounding_bound_m  # noqa: E402
from eclips_disturbance.telescope_node import PARAMS  # noqa: E402

BAG = Path(__file__).resolve().parents[1] / "bags" / "sample_b"
_EVICT_BYTES = 64 * 2 ** 20
NODE_BLOCK_FRAMES = next(p.default for p in PARAMS if p.name == "synthesis_block_frames")


def compare(source: TelescopeSource, double: TelescopeSource, exposure_s: float, frame_step: int) -> dict:
    """Largest error of ``source``'s maps over every ``frame_step``-th frame of one period of the series."""
    pixels = np.flatnonzero(source.mask)
    static_m = double.mean_opd_m.reshape(-1)[pixels]
    largest_m = largest_of_bound = largest_of_rms = 0.0
    frames = range(0, double.period_frames, frame_step)
    for k in frames:
        coefficients = double.coefficients(k, exposure_s)
        exact_m = double.frame_opd_m(k, exposure_s).reshape(-1)[pixels]
        error_m = np.abs(source.frame_opd_m(k, exposure_s).reshape(-1)[pixels] - exact_m)
        bound_m = synthesis_rounding_bound_m(double.synthesis_matrix, coefficients, "float32")
        rms_m = math.sqrt(np.mean((exact_m - static_m) ** 2))
        largest_m = max(largest_m, float(error_m.max()))
        largest_of_bound = max(largest_of_bound, float((error_m / bound_m).max()))
        largest_of_rms = max(largest_of_rms, float(error_m.max()) / rms_m)
    return {"frames": len(frames), "largest_error_m": largest_m, "of_bound": largest_of_bound,
            "of_frame_rms": largest_of_rms, "phase_rad": 2 * math.pi * largest_m / WAVELENGTH_M}


def time_synthesis(sources: dict, exposure_s: float, repeats: int, number: int) -> dict:
    """Best batch [ms a frame] of each source's maps of ``number`` consecutive frames, in cache and from memory."""
    evict = np.ones(_EVICT_BYTES // 8)
    best = {(name, where): math.inf for name in sources for where in ("cache", "memory")}
    first = 0
    for _ in range(repeats):
        for name, source in sources.items():
            frames = range(first, first + number)
            source.frame_opd_m(first + 2 * number, exposure_s)  # warm, in a block other than the timed ones
            started = time.perf_counter()
            for k in frames:
                source.frame_opd_m(k, exposure_s)
            best[name, "cache"] = min(best[name, "cache"], (time.perf_counter() - started) / number)
            total_s = 0.0
            for k in frames:
                evict.sum()
                started = time.perf_counter()
                source.frame_opd_m(k + number, exposure_s)
                total_s += time.perf_counter() - started
            best[name, "memory"] = min(best[name, "memory"], total_s / number)
        first += 2 * number
    return {key: 1e3 * seconds for key, seconds in best.items()}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bag", type=Path, default=BAG, help="modal OpdFrame bag (default: sample B)")
    parser.add_argument("--rate-hz", type=float, default=RATE_HZ, help="loop rate; the exposure is one period")
    parser.add_argument("--frame-step", type=int, default=97, help="compare every N-th frame of the series")
    parser.add_argument("--repeats", type=int, default=20, help="timed batches of each way (the best counts)")
    parser.add_argument("--number", type=int, default=64, help="consecutive frames a batch")
    parser.add_argument("--block-frames", type=int, default=NODE_BLOCK_FRAMES,
                        help="frames of a block (default: the telescope node's synthesis_block_frames)")
    args = parser.parse_args(argv)
    if min(args.frame_step, args.repeats, args.number, args.block_frames) < 1 or not args.rate_hz > 0:
        parser.error("--frame-step, --repeats, --number and --block-frames must be >= 1, --rate-hz > 0")
    blocks = f"float32, blocks of {args.block_frames}"
    ways = {"float64": ("float64", 1), "float32": ("float32", 1), blocks: ("float32", args.block_frames)}
    sources = {name: TelescopeSource.from_bag(args.bag, args.rate_hz, synthesis_dtype=dtype,
                                              synthesis_block_frames=block_frames)
               for name, (dtype, block_frames) in ways.items()}
    double = sources["float64"]
    if double.synthesis_matrix is None:
        parser.error(f"{args.bag}: not a modal bag (its basis is incomplete): the replay is of pixels, "
                     "with no synthesis")
    exposure_s = 1.0 / args.rate_hz
    pixels, modes = double.synthesis_matrix.shape
    print(f"{args.bag.name}: {pixels} pupil pixels x {modes} modes, {args.rate_hz:g} Hz, exposure-averaged")
    for name in ("float32", blocks):
        errors = compare(sources[name], double, exposure_s, args.frame_step)
        print(f"{name} against float64 over {errors['frames']} frames: largest pixel error "
              f"{errors['largest_error_m']:.2e} m, {errors['of_bound']:.3f} of its bound, "
              f"{errors['of_frame_rms']:.1e} of the frame's rms, {errors['phase_rad']:.1e} rad at "
              f"{WAVELENGTH_M * 1e9:g} nm")
    times = time_synthesis(sources, exposure_s, args.repeats, args.number)
    print(f"map of one frame, best of {args.repeats} batches of {args.number} consecutive frames, ms:")
    width = max(map(len, ways)) + 2
    print(f"{'':<{width}}{'in cache':>10}{'from memory':>13}")
    for name in ways:
        print(f"{name:<{width}}{times[name, 'cache']:10.3f}{times[name, 'memory']:13.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
