"""Learned controllers against the oracle ones, in emulated closed-loop runs: the table of docs/controllers.md.

Usage, from the repository root::

    python -m eclips_bringup.controller_comparison [--samples B,C] [--rates 100,1000]
        [--magnitudes -2,0,2,4,6,8,10] [--duration-s 20] [--grid-size-px 64] [--pixels-across 32]
        [--json docs/controllers.json] [--doc docs/controllers.md] [--work-dir runs/controller_comparison]
    python -m eclips_bringup.controller_comparison --render-only

For every sample x rate x magnitude, one lockstep run (recorder on) per controller:

- ``integrator``: per-mode gains optimised on the true PSDs (the paper's oracle), fixed;
- ``adaptive integrator``: starts as that, gains re-optimised every update on POL PSDs;
- ``ARMA(2,2) oracle``: the paper's predictor optimised on the true PSDs, fixed;
- ``learned predictor``, ``LQG``: start as the oracle integrator, learned from POL
  (``eclips_rtc.learning``) and swapped in every ``learning_update_period_s``.

Figures of a run (from its bag): the total residual, rms over the controlled modes of the
ground-truth residual over the frames after ``--settle-s`` (learning included before it),
and the mean dark-hole intensity of the run's APLC model at that modal variance
(``eclips_analysis.analyze.build_contrast_model``); for the learned controllers, the
total residual over each update period against the telemetry seconds the controller
in use was fitted on (convergence). Each ratio of two controllers' residuals comes with its
standard error, paired: both runs replay the same disturbance with the same WFS noise seed,
so the error is that of their difference, from ``RESIDUAL_BLOCKS`` contiguous blocks of the
settled frames (:func:`ratio_with_error`). The document is rendered from the JSON alone;
``tests/test_controller_comparison.py`` fails when they disagree.
"""
from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

import numpy as np
from scipy.signal import welch

from eclips_analysis.analyze import build_contrast_model
from eclips_analysis.loop_events import EventKind
from eclips_analysis.runs import load_run, run_inputs

from .loop import run_loop
from .prepare import RunSpec, prepare_run

DEFAULT_JSON = Path("docs/controllers.json")
DEFAULT_DOC = Path("docs/controllers.md")
#: Label: (RunSpec.controller, RunSpec.learning).
CONTROLLERS = {
    "integrator": ("integrator", ""),
    "adaptive integrator": ("integrator", "adaptive_integrator"),
    "ARMA(2,2) oracle": ("predictive", ""),
    "learned predictor": ("integrator", "learned_predictor"),
    "LQG": ("integrator", "lqg"),
}
_SWAP = re.compile(r"fit \d+ on (\d+) frames swapped in at WFS frame (\d+)")
#: Contiguous blocks of the settled frames whose mean squared residuals give a ratio's standard error.
RESIDUAL_BLOCKS = 20
#: Sample B's PC1 vibration line [Hz] (eclips_disturbance.synthetic) and the band its PSD peak is sought in.
LINE_HZ, LINE_BAND_HZ = 16.5, (15.5, 17.5)


def line_rejection(disturbance_m: np.ndarray, residual_m: np.ndarray, rate_hz: float) -> float:
    """PSD of mode 0's disturbance over its residual's at the disturbance's peak within LINE_BAND_HZ."""
    nperseg = min(disturbance_m.shape[0], int(2 ** np.round(np.log2(4.0 * rate_hz))))
    f_hz, psd_disturbance = welch(disturbance_m[:, 0], fs=rate_hz, nperseg=nperseg)
    _, psd_residual = welch(residual_m[:, 0], fs=rate_hz, nperseg=nperseg)
    band = (f_hz >= LINE_BAND_HZ[0]) & (f_hz <= LINE_BAND_HZ[1])
    peak = np.flatnonzero(band)[np.argmax(psd_disturbance[band])]
    return float(psd_disturbance[peak] / psd_residual[peak])


def ratio_with_error(numerator_m2, denominator_m2) -> tuple[float, float]:
    """Ratio of two runs' rms residuals and its standard error, from the block means (B,) of their
    total squared residual over the same frames.

    The ratio of the mean squares is ``R = sum(L) / sum(I)``; its error, by the delta
    method, is the scatter of the paired ``L_b - R I_b`` over the blocks, ``std / sqrt(B)``,
    over ``mean(I)``; the rms ratio is ``sqrt(R)``, its error half of R's relative one.
    Blocks as long as the residual's correlation time or longer make the blocks nearly
    independent (0.5 s here: 50 frames at 100 Hz, 500 at 1 kHz).
    """
    num, den = np.asarray(numerator_m2, dtype=float), np.asarray(denominator_m2, dtype=float)
    if num.shape != den.shape or num.ndim != 1 or num.size < 2:
        raise ValueError(f"block means must be two (B,) arrays with B >= 2, got {num.shape} and {den.shape}")
    ratio_m2 = num.sum() / den.sum()
    error_m2 = np.std(num - ratio_m2 * den, ddof=1) / np.sqrt(num.size) / den.mean()
    ratio = float(np.sqrt(ratio_m2))
    return ratio, float(error_m2 / (2.0 * ratio))


def measure_run(bag: Path, settle_s: float, rate_hz: float, model_cache: dict) -> dict:
    """Total residual, dark hole and convergence of one recorded run."""
    run = load_run(bag)
    residual = run.records["residual"]
    frames = residual.frame_index - residual.frame_index[0]
    values = residual.coefficients_m
    settled = frames >= settle_s * rate_hz
    variance_m2 = np.mean(values[settled] ** 2, axis=0)
    key = (values.shape[1], residual.basis_id)
    if key not in model_cache:
        model_cache[key] = build_contrast_model("aplc", values.shape[1], run_inputs(run)["basis"])[0]
    swaps = [(int(m.group(1)), int(m.group(2))) for e in run.events
             if e.kind is EventKind.CONTROLLER_UPDATE and (m := _SWAP.search(e.message))]
    refused = sum(1 for e in run.events if e.kind is EventKind.CONTROLLER_UPDATE and "refused" in e.message)
    convergence = []
    bounds = [s[1] for s in swaps] + [int(frames[-1]) + 1]
    for (used, start), end in zip(swaps, bounds[1:]):
        window = (frames >= start) & (frames < end)
        if window.any():
            convergence.append([used / rate_hz, float(np.sqrt(np.sum(np.mean(values[window] ** 2, axis=0))))])
    disturbance = run.records["disturbance"].coefficients_m
    opened = run.rtc["opened"]
    return {"opened": opened["message"] if opened else "",
            "residual_rms_m": float(np.sqrt(variance_m2.sum())),
            "line_rejection": line_rejection(disturbance[settled], values[settled], rate_hz),
            "dark_hole_mean": float(model_cache[key].mean_intensity(variance_m2)),
            "block_variance_m2": [float(np.mean(block)) for block in
                                  np.array_split(np.sum(values[settled] ** 2, axis=1), RESIDUAL_BLOCKS)],
            "swaps": len(swaps), "refused": refused, "convergence": convergence}


def run_case(sample: str, rate_hz: float, magnitude_v: float, label: str, args, model_cache: dict) -> dict:
    controller, learning = CONTROLLERS[label]
    spec = RunSpec(sample=sample, magnitude_v=magnitude_v, rate_hz=rate_hz, controller=controller,
                   learning=learning, duration_s=args.duration_s, grid_size_px=args.grid_size_px,
                   series_duration_s=args.series_duration_s, pixels_across=args.pixels_across)
    run_dir = Path(args.work_dir) / spec.name()
    bag = run_dir / "bag"
    if not (bag / "metadata.yaml").exists():
        if run_dir.exists():
            raise SystemExit(f"{run_dir}: an unfinished run folder; remove it and run again")
        params_file = prepare_run(spec, run_dir, Path(args.bags_dir), Path(args.cache_dir))
        failed = run_loop(str(params_file)) != 0
        if failed and not (bag / "metadata.yaml").exists():
            raise SystemExit(f"{run_dir}: the loop failed (see its log above)")
    else:
        failed = False
    result = measure_run(bag, args.settle_s, rate_hz, model_cache)
    # A loop the RTC opened (its divergence detector) is a result, reported as such; any other
    # failure stops the comparison.
    if failed and not result["opened"]:
        raise SystemExit(f"{run_dir}: the loop failed (see its log above)")
    return result


def render(doc: dict) -> str:
    """docs/controllers.md from the comparison's JSON."""
    s = doc["settings"]
    lines = ["# Learned controllers against the oracle ones",
             "",
             "Generated by `./eclips exec python -m eclips_bringup.controller_comparison "
             f"{doc['command_flags']}` (do not edit: `tests/test_controller_comparison.py` checks that this file "
             "is the rendering of `docs/controllers.json`).",
             "",
             f"Lockstep runs, {s['duration_s']:g} s each, {s['grid_size_px']} px pupil grid, {s['pixels_across']} px "
             f"WFS, 10 modes, 1.5 frames of delay. Figures over the frames after {s['settle_s']:g} s: total residual "
             "(rms over the 10 modes of the ground-truth frame residual) and the mean dark-hole intensity of the APLC "
             "model at that modal variance. `integrator` and `ARMA(2,2) oracle` are optimised on the true PSDs of "
             "the replayed series (the paper's oracle); the others start as the oracle integrator and learn from "
             "the RTC's pseudo-open-loop telemetry every "
             f"{s['learning_update_period_s']:g} s on the last {s['learning_window_s']:g} s.",
             ""]
    labels = list(CONTROLLERS)
    for case in doc["cases"]:
        lines += [f"## Sample {case['sample']}, {case['rate_hz']:g} Hz", "",
                  "| M_V | " + " | ".join(f"{lab} residual [pm] / DH" for lab in labels) + " |",
                  "|---|" + "---|" * len(labels)]
        opened = []
        for row in case["rows"]:
            cells = [f"{row[lab]['residual_rms_m'] * 1e12:.2f} / {row[lab]['dark_hole_mean']:.2e}"
                     if not row[lab].get("opened") else "loop opened" for lab in labels]
            lines.append(f"| {row['magnitude_v']:g} | " + " | ".join(cells) + " |")
            opened += [f"M_V {row['magnitude_v']:g}, {lab}: {row[lab]['opened']}" for lab in labels
                       if row[lab].get("opened")]
        if opened:
            lines += ["", "Loops the RTC opened (their figures are not a closed loop's): " + "; ".join(opened) + "."]
        lines += ["", f"Mode 1 (PC1) at its {LINE_HZ:g} Hz line, disturbance PSD / residual PSD: " + "; ".join(
            f"M_V {row['magnitude_v']:g}: " + ", ".join(f"{lab} {row[lab]['line_rejection']:.3g}" for lab in labels)
            for row in case["rows"]) + "."]
        lines += ["", "Learned predictor / ARMA(2,2) oracle, residual (paired standard error): "
                  + _ratios(case, "learned predictor", "ARMA(2,2) oracle"),
                  "", "LQG / integrator, residual (paired standard error): " + _ratios(case, "LQG", "integrator"),
                  "",
            "Convergence (total residual [pm] over each update period, against the telemetry seconds the "
            "controller in use was fitted on):", ""]
        for row in case["rows"]:
            for lab in ("learned predictor", "LQG", "adaptive integrator"):
                points = row[lab]["convergence"]
                text = ", ".join(f"{t:g} s: {r * 1e12:.2f}" for t, r in points) or "no swap"
                lines.append(f"- M_V {row['magnitude_v']:g}, {lab} ({row[lab]['swaps']} swaps, "
                             f"{row[lab]['refused']} refused): {text}")
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"


def _ratios(case: dict, numerator: str, denominator: str) -> str:
    """``M_V m: ratio +- error`` of two controllers' residuals at each magnitude of ``case``."""
    cells = []
    for row in case["rows"]:
        num, den = row[numerator], row[denominator]
        if num.get("opened") or den.get("opened"):
            cells.append(f"M_V {row['magnitude_v']:g}: opened")
            continue
        ratio, error = ratio_with_error(num["block_variance_m2"], den["block_variance_m2"])
        cells.append(f"M_V {row['magnitude_v']:g}: {ratio:.3f} +- {error:.3f}")
    return ", ".join(cells) + "."


def _floats(text: str) -> list[float]:
    return [float(v) for v in text.split(",") if v.strip()]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m eclips_bringup.controller_comparison", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--samples", default="B,C")
    parser.add_argument("--rates", default="100,1000", help="loop rates [Hz], comma-separated")
    parser.add_argument("--magnitudes", default="-2,0,2,4,6,8,10", help="M_V, comma-separated")
    parser.add_argument("--duration-s", type=float, default=20.0)
    parser.add_argument("--settle-s", type=float, default=10.0, help="frames before this are not measured")
    parser.add_argument("--grid-size-px", type=int, default=64)
    parser.add_argument("--pixels-across", type=int, default=32)
    parser.add_argument("--series-duration-s", type=float, default=20.0)
    parser.add_argument("--json", default=str(DEFAULT_JSON))
    parser.add_argument("--doc", default=str(DEFAULT_DOC))
    parser.add_argument("--work-dir", default="runs/controller_comparison")
    parser.add_argument("--bags-dir", default="bags")
    parser.add_argument("--cache-dir", default="runs/cache")
    parser.add_argument("--render-only", action="store_true", help="rewrite --doc from --json, run nothing")
    args = parser.parse_args(argv)
    if args.render_only:
        Path(args.doc).write_text(render(json.loads(Path(args.json).read_text())))
        return 0
    from .nodes import default_params_file
    from eclips_common.param_file import read_parameter_file
    rtc = read_parameter_file(default_params_file()).of("rtc")
    flags = (f"--samples {args.samples} --rates {args.rates} --magnitudes={args.magnitudes} "
             f"--duration-s {args.duration_s:g} --settle-s {args.settle_s:g} --grid-size-px {args.grid_size_px} "
             f"--pixels-across {args.pixels_across}")
    doc = {"command_flags": flags,
           "settings": {"duration_s": args.duration_s, "settle_s": args.settle_s, "grid_size_px": args.grid_size_px,
                        "pixels_across": args.pixels_across,
                        "learning_update_period_s": rtc["learning_update_period_s"],
                        "learning_window_s": rtc["learning_window_s"]},
           "cases": []}
    cache: dict = {}
    for sample in args.samples.split(","):
        for rate_hz in _floats(args.rates):
            rows = []
            for magnitude_v in _floats(args.magnitudes):
                row = {"magnitude_v": magnitude_v}
                for label in CONTROLLERS:
                    row[label] = run_case(sample, rate_hz, magnitude_v, label, args, cache)
                    print(f"sample {sample} {rate_hz:g} Hz M_V {magnitude_v:g} {label}: "
                          f"{row[label]['residual_rms_m'] * 1e12:.2f} pm, DH {row[label]['dark_hole_mean']:.2e}",
                          flush=True)
                rows.append(row)
            doc["cases"].append({"sample": sample, "rate_hz": rate_hz, "rows": rows})
            Path(args.json).write_text(json.dumps(doc, indent=1))
    Path(args.doc).write_text(render(doc))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
