"""Per-frame compute of the loop's physics, stage by stage, before and after the optimisation.

Run::

    ./eclips exec python benchmarks/bench_frame_compute.py
    ./eclips exec python benchmarks/bench_frame_compute.py --frames 500 --pixels-across 32

The objects are built as the nodes build them (telescope replay of the sample B
bag in the telescope node's blocks of frames, fast ZWFS behind a 64 px camera, the
bag's PCA basis, the 64x64-actuator DM driven on the first 10 modes, an RTC with
integrators on a calibration of every basis mode) and one closed loop runs in
lockstep order: telescope frame, WFS exposure, ground truth, RTC estimate and
control, DM OPD. The same loop runs through ``Baseline`` (the per-frame path of
commit a0d63fd, reproduced below from the objects' data) and through the nodes'
current calls (``Current``), in alternating rounds; each stage is timed per frame
after a warm-up, and the images, truths and estimates of the two are compared
frame by frame. The ground truth is each path's own: the baseline projects the
frame's OPD and residual maps on every basis mode; the nodes take the frame's
projection from the telescope's coefficients (a 40 x 40 product) and subtract the
exposure's mean of the DM states' modal truths.

Grid sizes other than 128 px replay a synthetic sample B series (the bag is 128 px).
"""
from __future__ import annotations

import argparse
import math
import os
import time
from pathlib import Path

# One BLAS thread, as the supervised nodes run (and threaded BLAS on a shared
# 2-core machine scatters the timings).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import numpy as np  # noqa: E402  (after the thread settings)

from eclips_disturbance.pca import PcaBasis, pca  # noqa: E402
from eclips_disturbance.pupil import make_luvoir_a_pupil  # noqa: E402
from eclips_disturbance.replay import TelescopeSource  # noqa: E402
from eclips_disturbance.synthetic import generate_sample, sample_basis_id  # noqa: E402
from eclips_disturbance.telescope_node import PARAMS as TELESCOPE_PARAMS  # noqa: E402
from eclips_dm.dm import DeformableMirror, ModalDm  # noqa: E402
from eclips_dm.driver import DmDriver  # noqa: E402
from eclips_dm.state import opd_of_shape, shape_of_command  # noqa: E402
from eclips_rtc.rtc import ControllerSet, ModalRtc  # noqa: E402
from eclips_rtc.transfer import LoopModel  # noqa: E402
from eclips_wfs.calibrate import calibrate_basis  # noqa: E402
from eclips_wfs.detector import GAUSSIAN_PHOTON_THRESHOLD_E, ZwfsDetector  # noqa: E402
from eclips_wfs.sensor import DmHistory, DmTruth, ExposureModel, ModalDmHistory  # noqa: E402
from eclips_wfs.zwfs import make_zwfs_pair  # noqa: E402

BAG = Path(__file__).resolve().parents[1] / "bags" / "sample_b"
STAGES = ("telescope", "wfs", "truth", "rtc", "dm")
STAGE_NAMES = {"telescope": "telescope exposure-averaged OPD",
               "wfs": "WFS exposure (DM mean, ZWFS, binning, noise)",
               "truth": "ground truth (telescope's projection, DM truths)",
               "rtc": "RTC estimate + control",
               "dm": "DM command -> OPD"}
DELAY_FRAMES = 1.5
SEED = 1
#: The telescope node's default: frames synthesised together.
BLOCK_FRAMES = next(p.default for p in TELESCOPE_PARAMS if p.name == "synthesis_block_frames")


class Loop:
    """The loop's objects, as the nodes build them."""

    def __init__(self, grid_size_px: int, pixels_across: int, rate_hz: float, num_modes: int,
                 magnitude_v: float):
        self.period_s = 1.0 / rate_hz
        self.magnitude_v = magnitude_v
        pupil = make_luvoir_a_pupil(grid_size_px)
        _, fast = make_zwfs_pair(pupil, dot_diameter_lod=1.06)
        self.detector = ZwfsDetector(fast, pixels_across, read_noise_e=1.0)
        self.exposure = ExposureModel(self.detector, magnitude_v, self.period_s, SEED)
        # The baseline's telescope synthesises in float64 one frame at a time, as the old code did;
        # the nodes' in float32, in blocks.
        ways = (("float32", BLOCK_FRAMES), ("float64", 1))
        if grid_size_px == 128:
            self.source, self.source_float64 = (
                TelescopeSource.from_bag(BAG, rate_hz, synthesis_dtype=dtype, synthesis_block_frames=block)
                for dtype, block in ways)
            self.basis = PcaBasis.load(BAG / "basis.npz")
        else:
            series = generate_sample("B", duration_s=2.0, grid_size_px=grid_size_px)
            self.basis = pca(series, basis_id=sample_basis_id("B"))
            self.source, self.source_float64 = (
                TelescopeSource.from_series(series, rate_hz, basis=self.basis, synthesis_dtype=dtype,
                                            synthesis_block_frames=block)
                for dtype, block in ways)
        mirror = DeformableMirror(make_luvoir_a_pupil(grid_size_px), 64, 1e-6)
        self.driver = DmDriver(ModalDm(mirror, self.basis.modes_m[:num_modes]), DELAY_FRAMES,
                               self.period_s)
        calibration = calibrate_basis(self.basis, pixels_across)
        self.controllers = ControllerSet.integrators([0.3] * num_modes, calibration.basis_id,
                                                     rate_hz, DELAY_FRAMES)
        loop = LoopModel(rate_hz, DELAY_FRAMES)
        self.rtc = ModalRtc(calibration, self.controllers.bank(loop), loop)


class Baseline:
    """The per-frame path of commit a0d63fd, on the data of a `Loop`'s objects.

    Everything the old code precomputed at construction is precomputed here
    too (the full-grid ZWFS coefficients, the full-grid projector, the
    synthesis matrix); the per-frame arithmetic is the old code's, line for line.
    """

    def __init__(self, loop: Loop):
        self.loop = loop
        fast = loop.detector.model
        p, b, theta = fast.amplitude, fast.dot_amplitude, fast.phase_step_rad
        self.c0 = p ** 2 + 2 * b ** 2 * (1 - np.cos(theta))
        self.c_sin = 2 * p * b * np.sin(theta)
        self.c_cos = 2 * p * b * (1 - np.cos(theta))
        self.k_rad_per_m = 2 * np.pi / fast.wavelength_m
        basis = loop.basis
        weights = np.where(basis.mask, basis.modes_m, 0.0) / basis.mask.sum()
        self.projector = np.ascontiguousarray(weights.reshape(len(weights), -1).T)
        source = loop.source_float64
        self.synthesis = source.synthesis_matrix
        self.stream = source._exposure_stream(loop.period_s)
        self.reset()

    def reset(self) -> None:
        """A flat DM since forever."""
        self.dm_times_s = [-math.inf]
        self.dm_states = [np.zeros(self.loop.basis.mask.shape)]

    def telescope(self, k: int) -> np.ndarray:
        source = self.loop.source_float64
        opd_m = source.mean_opd_m.copy()
        opd_m[source.mask] += self.synthesis @ self.stream[source._index(k)]
        return opd_m

    def dm_mean(self, start_s: float, end_s: float) -> np.ndarray:
        times = self.dm_times_s + [math.inf]
        mean = np.zeros_like(self.dm_states[0])
        for i, state in enumerate(self.dm_states):
            held_s = min(times[i + 1], end_s) - max(times[i], start_s)
            if held_s > 0:
                mean += (held_s / (end_s - start_s)) * state
        return mean

    def dm_discard_before(self, time_s: float) -> None:
        keep = max(0, np.searchsorted(self.dm_times_s, time_s, side="right") - 1)
        del self.dm_times_s[:keep], self.dm_states[:keep]

    def expose(self, k: int, opd_m: np.ndarray, start_s: float, end_s: float):
        detector = self.loop.detector
        residual_m = opd_m - self.dm_mean(start_s, end_s)
        rng = np.random.default_rng([SEED, k])
        phase = self.k_rad_per_m * residual_m
        intensity = self.c0 + self.c_sin * np.sin(phase) - self.c_cos * np.cos(phase)
        n_cam = detector.pixels_across
        f = intensity.shape[-1] // n_cam
        binned = intensity.reshape(n_cam, f, n_cam, f).mean(axis=(-3, -1))
        mean_e = binned * float(detector.budget.photons_per_pixel(
            self.loop.magnitude_v, self.loop.period_s, n_cam))
        if np.any(mean_e < 0):
            raise ValueError("mean_e must be >= 0")
        bright = mean_e >= GAUSSIAN_PHOTON_THRESHOLD_E
        sigma_e = np.sqrt(np.where(bright, mean_e, 0.0) + detector.read_noise_e ** 2)
        noisy = np.where(bright, mean_e, 0.0) + sigma_e * rng.standard_normal(mean_e.shape)
        dim = (mean_e > 0) & ~bright
        noisy[dim] += rng.poisson(mean_e[dim])
        return noisy, residual_m

    def truth(self, k: int, opd_m: np.ndarray, residual_m: np.ndarray, start_s: float, end_s: float) -> np.ndarray:
        return np.stack([opd_m, residual_m]).reshape(2, -1) @ self.projector

    def estimate(self, image_e: np.ndarray) -> np.ndarray:
        rtc = self.loop.rtc
        estimate_m = rtc.calibration.reconstruct(image_e)
        bad = np.nonzero(~np.isfinite(estimate_m[:rtc.num_modes]))[0]
        if bad.size:
            raise ValueError(f"estimate has non-finite values at modes {bad.tolist()}")
        return estimate_m

    def dm(self, command_m: np.ndarray) -> np.ndarray:
        modal = self.loop.driver.modal_dm
        actuators_m = modal.mode_to_actuator_m @ command_m
        clipped = int(np.count_nonzero(np.abs(actuators_m) > self.loop.driver.modal_dm.dm.stroke_m))
        if clipped:
            return modal.dm.opd_m(actuators_m)
        return np.tensordot(command_m, modal.fitted_opd_m, axes=1)

    def dm_add(self, time_s: float, opd_m: np.ndarray) -> None:
        self.dm_times_s.append(time_s)
        self.dm_states.append(opd_m)


class Current:
    """The per-frame calls of the nodes on the current code."""

    def __init__(self, loop: Loop):
        self.loop = loop
        # The telescope node's projection of a frame from its coefficients, and the WFS node's
        # truth of a DM state.
        self.projection = loop.source.projection_onto(loop.basis)
        self.dm_truth = DmTruth(loop.basis, loop.driver.modal_dm.fitted_opd_m)
        self.reset()

    def reset(self) -> None:
        """A flat DM since forever."""
        self.loop.exposure.dm = ModalDmHistory(self.loop.driver.modal_dm)
        self.dm_truths = DmHistory(np.zeros(self.loop.basis.num_modes))
        self.shape = None

    def telescope(self, k: int) -> np.ndarray:
        return self.loop.source.frame_opd_m(k, self.loop.period_s)

    def expose(self, k: int, opd_m: np.ndarray, start_s: float, end_s: float):
        result = self.loop.exposure.expose(k, opd_m, start_s, end_s)
        return result.image_e, result.residual_opd_m

    def dm_discard_before(self, time_s: float) -> None:
        self.loop.exposure.dm.discard_before(time_s)

    def truth(self, k: int, opd_m: np.ndarray, residual_m: np.ndarray, start_s: float, end_s: float) -> np.ndarray:
        disturbance_m = self.loop.source.coefficients(k, self.loop.period_s) @ self.projection[0] + self.projection[1]
        truths_m = np.stack([disturbance_m, disturbance_m - self.dm_truths.mean_opd_m(start_s, end_s)])
        self.dm_truths.discard_before(end_s)
        return truths_m

    def estimate(self, image_e: np.ndarray) -> np.ndarray:
        return self.loop.rtc.estimate(image_e)

    def dm(self, command_m: np.ndarray) -> np.ndarray | None:
        """The WFS node's map of the state: only of clipped strokes (ModalDmHistory)."""
        self.shape = shape_of_command(self.loop.driver.modal_dm, command_m)
        if self.shape.actuators_m is None:
            return None
        return opd_of_shape(self.loop.driver.modal_dm, self.shape.modal_m, self.shape.actuators_m)

    def dm_add(self, time_s: float, opd_m: np.ndarray | None) -> None:
        self.loop.exposure.dm.add(time_s, self.shape.modal_m, opd_m)
        self.dm_truths.add(time_s, self.dm_truth.of_state(self.shape.modal_m, self.shape.actuators_m, opd_m))


def run_loop(path, loop: Loop, frames: int, warmup: int, keep: int):
    """Close the loop for ``warmup + frames`` frames through ``path``.

    Returns the per-stage times [s] of the timed frames, (frames, stages), and
    the image, truths and estimate of the first ``keep`` frames.
    """
    loop.rtc.reset()
    path.reset()
    times_s = np.zeros((frames, len(STAGES)))
    kept = []
    clock = time.perf_counter
    period_s = loop.period_s
    for k in range(warmup + frames):
        start_s, end_s = k * period_s, (k + 1) * period_s
        t0 = clock()
        opd_m = path.telescope(k + 1)
        t1 = clock()
        image_e, residual_m = path.expose(k, opd_m, start_s, end_s)
        path.dm_discard_before(end_s)
        t2 = clock()
        truths_m = path.truth(k + 1, opd_m, residual_m, start_s, end_s)
        t3 = clock()
        estimate_m = path.estimate(image_e)
        command_m = loop.rtc.control(estimate_m)
        t4 = clock()
        dm_opd_m = path.dm(command_m)
        path.dm_add(loop.driver.apply_time_s(end_s), dm_opd_m)
        t5 = clock()
        if k >= warmup:
            times_s[k - warmup] = (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4)
        if k < keep:
            kept.append((image_e, truths_m, estimate_m))
    return times_s, kept


def compare(before, after) -> dict[str, float]:
    """Largest difference of each output, relative to its largest value, over the kept frames."""
    out = {}
    for i, name in enumerate(("image_e", "truths_m", "estimate_m")):
        ref = np.stack([frame[i] for frame in before])
        new = np.stack([frame[i] for frame in after])
        out[name] = float(np.abs(new - ref).max() / np.abs(ref).max())
    return out


def print_table(before_s: np.ndarray, after_s: np.ndarray) -> None:
    head = (f"{'stage':<50} {'before med':>10} {'mean':>7} {'p99':>7} {'after med':>10} {'mean':>7} {'p99':>7} "
            f"{'speed-up (mean)':>15}")
    print(head)
    print("-" * len(head))
    rows = [(STAGE_NAMES[s], before_s[:, i], after_s[:, i]) for i, s in enumerate(STAGES)]
    rows.append(("TOTAL per frame", before_s.sum(axis=1), after_s.sum(axis=1)))
    for name, b, a in rows:
        if name == "TOTAL per frame":
            print("-" * len(head))
        print(f"{name:<50} {np.median(b) * 1e3:10.3f} {b.mean() * 1e3:7.3f} {np.percentile(b, 99) * 1e3:7.3f} "
              f"{np.median(a) * 1e3:10.3f} {a.mean() * 1e3:7.3f} {np.percentile(a, 99) * 1e3:7.3f} "
              f"{b.mean() / a.mean():14.1f}x")
    # The telescope pays for a block of frames on the block's first: its median hides that, its mean not.
    print("(milliseconds; medians, means and 99th percentiles over the timed frames; the TOTAL row is "
          "the per-frame sum of the stages)")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--grid-size-px", type=int, default=128,
                        help="pupil grid of the OPD frames (128: the sample B bag; others: synthetic sample B)")
    parser.add_argument("--pixels-across", type=int, default=64, help="WFS camera pixels across")
    parser.add_argument("--frames", type=int, default=2000, help="timed frames of each path, split over the rounds")
    parser.add_argument("--warmup", type=int, default=200, help="frames run before timing")
    parser.add_argument("--rate-hz", type=float, default=1000.0, help="loop rate")
    parser.add_argument("--num-modes", type=int, default=10, help="controlled modes")
    parser.add_argument("--magnitude-v", type=float, default=5.0,
                        help="star magnitude (0: every WFS pixel above the Gaussian photon-noise threshold at 1 kHz)")
    parser.add_argument("--keep", type=int, default=100, help="frames whose outputs are compared")
    parser.add_argument("--rounds", type=int, default=4,
                        help="alternating before/after runs the timed frames are split into")
    args = parser.parse_args(argv)
    if args.frames < 1 or args.warmup < 0 or args.keep < 1 or args.rounds < 1:
        parser.error("--frames, --keep and --rounds must be >= 1, --warmup >= 0")

    t0 = time.perf_counter()
    loop = Loop(args.grid_size_px, args.pixels_across, args.rate_hz, args.num_modes, args.magnitude_v)
    baseline = Baseline(loop)
    print(f"set-up {time.perf_counter() - t0:.1f} s: {args.grid_size_px} px grid, "
          f"{args.pixels_across} px camera, {loop.basis.num_modes} basis modes, {args.num_modes} "
          f"controlled, {args.rate_hz:g} Hz, m_V = {args.magnitude_v:g}, "
          f"OPENBLAS_NUM_THREADS={os.environ['OPENBLAS_NUM_THREADS']}")
    # Rounds alternate before and after, so that a change of the machine's load
    # (other users of the shared cores) weighs on both alike.
    current = Current(loop)
    per_round = max(1, args.frames // args.rounds)
    runs = {"before": [], "after": []}
    for _ in range(args.rounds):
        for name, path in (("before", baseline), ("after", current)):
            runs[name].append(run_loop(path, loop, per_round, args.warmup, args.keep))
    before_s = np.concatenate([times for times, _ in runs["before"]])
    after_s = np.concatenate([times for times, _ in runs["after"]])
    before_out, after_out = runs["before"][0][1], runs["after"][0][1]
    print()
    print_table(before_s, after_s)
    total_ms = after_s.sum(axis=1).mean() * 1e3
    print(f"\nafter: {total_ms:.3f} ms a frame (mean), {1e3 / total_ms:.0f} frames/s of physics "
          f"(before {before_s.sum(axis=1).mean() * 1e3:.3f} ms)")
    diffs = compare(before_out, after_out)
    print("largest difference after vs before over the first "
          f"{args.keep} frames, relative to the largest value: "
          + ", ".join(f"{name} {value:.1e}" for name, value in diffs.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
