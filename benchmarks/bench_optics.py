"""Optics timings: fast vs full ZWFS per frame, and contrast of a 20 s series.

Run: PYTHONPATH=... python benchmarks/bench_optics.py
The full Fourier ZWFS is the baseline, timed in the same run as the fast model.
"""
from __future__ import annotations

import os
import time

# One BLAS thread: on a shared 2-core machine threaded BLAS oversubscribes and
# the timings scatter by 10x; the real-time node is single-threaded per frame too.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402  (after the thread settings)

from eclips_analysis.coronagraph import (AplcCoronagraph, full_mean_intensity,
                                         linearized_mean_intensity)
from eclips_analysis.contrast_model import ModalContrastModel
from eclips_disturbance.pca import pca
from eclips_disturbance.pupil import make_luvoir_a_pupil
from eclips_disturbance.synthetic import generate_sample
from eclips_wfs.detector import ZwfsDetector
from eclips_wfs.zwfs import make_zwfs_pair


def _time_per_call_s(func, repeats: int) -> float:
    func()  # warm caches
    t0 = time.perf_counter()
    for _ in range(repeats):
        func()
    return (time.perf_counter() - t0) / repeats


def bench_zwfs(repeats: int = 50) -> None:
    rng = np.random.default_rng(0)
    for grid_px in (64, 128):
        full, fast = make_zwfs_pair(make_luvoir_a_pupil(grid_px))
        opd = 100e-12 * rng.standard_normal((grid_px, grid_px))
        det_full = ZwfsDetector(full, pixels_across=grid_px)
        det_fast = ZwfsDetector(fast, pixels_across=grid_px)
        t_full = _time_per_call_s(lambda: det_full.image_e(opd, 0.0, 1e-3, rng), repeats)
        t_fast = _time_per_call_s(lambda: det_fast.image_e(opd, 0.0, 1e-3, rng), repeats)
        t_full_model = _time_per_call_s(lambda: full.intensity(opd), repeats)
        t_fast_model = _time_per_call_s(lambda: fast.intensity(opd), repeats)
        print(f"ZWFS {grid_px:3d} px: model alone full {t_full_model * 1e3:6.3f} ms, fast "
              f"{t_fast_model * 1e3:6.3f} ms ({t_full_model / t_fast_model:.0f}x); camera frame "
              f"(model + binning + Poisson + read noise) full {t_full * 1e3:6.2f} ms, "
              f"fast {t_fast * 1e3:6.2f} ms")


def bench_contrast(num_modes: int = 10, full_frames: int = 20) -> None:
    t0 = time.perf_counter()
    series = generate_sample("B", duration_s=20.0)
    basis = pca(series, num_modes=num_modes)
    t_series = time.perf_counter() - t0
    cor = AplcCoronagraph()
    t0 = time.perf_counter()
    e0, de = cor.e0(), cor.mode_fields(basis.modes_m)
    model = ModalContrastModel(e0, de, cor.dark_hole_mask, cor.wavelengths_m)
    t_model = time.perf_counter() - t0
    t0 = time.perf_counter()
    mean_long = model.mean_intensity(basis.coefficients_m.var(axis=0))
    t_long = time.perf_counter() - t0
    t0 = time.perf_counter()
    per_frame = linearized_mean_intensity(cor, e0, de, basis.coefficients_m)
    t_frames = time.perf_counter() - t0
    t0 = time.perf_counter()
    full_mean_intensity(cor, series.opd_frames_m(0, full_frames))
    t_full = (time.perf_counter() - t0) / full_frames
    n = series.num_frames
    print(f"sample B 20 s ({n} frames): generate + PCA {t_series:.1f} s; "
          f"E0 and {num_modes} dE at {len(cor.wavelengths_m)} wavelengths {t_model:.2f} s")
    print(f"  long-exposure model {t_long * 1e6:.0f} us -> {mean_long:.3e}; per-frame linear "
          f"{t_frames:.2f} s -> mean {per_frame.mean():.3e}; full propagation "
          f"{t_full * 1e3:.1f} ms/frame ({t_full * n:.0f} s for the series)")


if __name__ == "__main__":
    bench_zwfs()
    bench_contrast()
