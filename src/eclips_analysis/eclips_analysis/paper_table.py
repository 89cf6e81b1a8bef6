"""Markdown table of the paper's section 4 claims beside this model's values.

Usage::

    python -m eclips_analysis.paper_table [--results results/analytic] [--output docs/paper_comparison.md]

Reads the ``summary.json`` written by ``eclips_analysis.sweeps`` (run it first).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

DEFAULT_OUTPUT = Path(__file__).resolve().parents[3] / "docs" / "paper_comparison.md"

# Why this model's noise differs from the paper's, in one place for every row.
NOISE_NOTE = ("our ideal phase sensor (beta = 1, exact (G^T G)^-1 of binned PCs) propagates "
              "less noise than the paper's PROPER ZWFS matrix, so thresholds sit at fainter "
              "magnitudes")


def _fmt(value, spec=".2g"):
    if value is None:
        return "not swept"
    if isinstance(value, float) and np.isnan(value):
        return "never in the swept range"
    return format(value, spec)


def _sampling_rows(summary):
    mags = np.asarray(summary["magnitudes_v"])
    best = summary["sampling_best_per_magnitude"]
    curves = summary["sampling_curves"]

    def best_in(selector):
        chosen = [b for m, b in zip(mags, best) if selector(m)]
        return ", ".join(sorted(set(chosen))) if chosen else "not swept"

    at6 = None
    if "32px_100Hz" in curves and np.any(mags == 6.0):
        at6 = curves["32px_100Hz"][int(np.nonzero(mags == 6.0)[0][0])]
    return [
        ("WFS sampling, sample C, predictive, M_V >= 4", "32 px at 100 Hz best",
         best_in(lambda m: m >= 4),
         "an ideal phase sensor loses no sensitivity on coarse samplings of these PCs, "
         "so the paper's trade (fewer pixels, worse (G^T G)^-1) is weaker here"),
        ("same, 0 < M_V <= 4", "more pixels", best_in(lambda m: 0 < m <= 4),
         "contrast is a STAND-IN (equal sensitivity per mode), so only the ordering is meaningful"),
        ("same, M_V < 0", "64 px at 1 kHz", best_in(lambda m: m < 0),
         "for an ideal sensor diag (G^T G)^-1 ~ 1/Npix offsets the per-pixel noise ~ Npix, so "
         "the sampling is nearly neutral and the finest sampling wins by its fidelity"),
        ("contrast at M_V = 6, 32 px, 100 Hz, sample C", "1.4e-9", _fmt(at6),
         "STAND-IN contrast model: absolute contrasts are not predictions"),
    ]


def build_rows(summary: dict) -> list[tuple[str, str, str, str]]:
    """(claim, paper, this model, comment) rows."""
    mags = np.asarray(summary["magnitudes_v"])
    contrast = summary["contrast"]
    pistons = summary["pistons"]
    only_pc1 = summary["B_OI_1kHz_only_PC1_mags"]
    b_oi = np.asarray(contrast["B_OI_1kHz"])
    c_curves = summary["sampling_curves"]
    px = summary["config"]["pixels_across"]
    faint = mags >= 6
    slow_wins = None
    if f"{px}px_100Hz" in c_curves and f"{px}px_1000Hz" in c_curves and faint.any():
        slow = np.asarray(c_curves[f"{px}px_100Hz"])[faint]
        fast = np.asarray(c_curves[f"{px}px_1000Hz"])[faint]
        slow_wins = bool(np.all(slow <= fast))
    gains = np.asarray(summary["B_OI_gains"])
    with_gain = np.nonzero(np.any(gains > 0, axis=1))[0]
    last_gains = ", ".join(f"PC{k + 1}" for k in np.nonzero(gains[with_gain[-1]] > 0)[0]) \
        if with_gain.size else "none"
    piston_ratio = pistons["total_rms_pm"][int(np.argmin(mags))] / pistons["open_loop_rms_pm"]
    return [
        ("Integrator (1 kHz, 64 px, sample B) helps only for", "M_V < 1",
         f"M_V <= {_fmt(summary['B_OI_1kHz_faintest_helping_mag'], 'g')}", NOISE_NOTE),
        ("All integrator gains 0 fainter than", "M_V = 1",
         f"M_V > {_fmt(summary['B_OI_1kHz_all_gains_zero_fainter_than'], 'g')}",
         "same cause; the paper's magnitude grid and BFGS optimiser are not published"),
        ("Only PC1 controlled for", "0.2 < M_V < 1",
         ", ".join(f"{m:g}" for m in only_pc1) if only_pc1 else "no magnitude of the grid",
         f"at the faintest corrected magnitude the modes with a gain are {last_gains}; the "
         "integrator cannot use PC1's 16.5 Hz line, which it amplifies"),
        ("Total residual halved at", "M_V = -2.3",
         f"M_V = {_fmt(summary['B_OI_1kHz_halving_mag'], '.2f')}", NOISE_NOTE),
        ("Predictive (100 Hz, p = q = 2) helps up to", "M_V ~ 7-8",
         f"M_V <= {_fmt(summary['B_PC_100Hz_faintest_helping_mag'], 'g')}",
         "help defined as > 1 % lower total rms than open loop"),
        ("Sample B open-loop mean DH intensity", "9.45e-11", _fmt(contrast["B_open_loop"]),
         "the STAND-IN model is calibrated on this number (10 PCs hold < 100 % of the variance)"),
        ("M_V = -4 integrator brings B to A's open-loop level", "yes",
         f"B {b_oi[int(np.argmin(mags))]:.2g} vs A {contrast['A_open_loop']:.2g}",
         "STAND-IN contrast: the comparison tests residual variances, not coronagraph physics"),
        ("Sample C: 100 Hz beats 1 kHz on faint stars (M_V >= 6)", "yes",
         "yes" if slow_wins else ("no" if slow_wins is not None else "not swept"),
         "photon-limited noise PSDs 2 T sigma^2 do not depend on the rate, so a 1 kHz loop "
         "can mimic a 100 Hz one with a 10x lower gain and less lag; only read noise "
         "(1 e-, felt below ~10 photons per pixel per frame) favours the slow loop"
         if slow_wins is False else "longer exposures beat read noise on faint stars"),
        *_sampling_rows(summary),
        ("Random pistons: first 10 PCs hold", "31.5 %",
         f"{100 * pistons['variance_fraction_first10']:.1f} %",
         "synthetic pistons follow the paper's recipe (equal variance, f^-1)"),
        ("Random pistons, predictive 100 Hz, brightest star: residual / open loop",
         "not sufficiently corrected", f"{piston_ratio:.2f}",
         "most of the variance sits in modes each below the noise"),
    ]


def render(summary: dict) -> str:
    """The Markdown document."""
    cfg = summary["config"]
    lines = [
        "# Paper claims vs this project's analytic model",
        "",
        "Generated by `python -m eclips_analysis.paper_table` from the sweep's `summary.json`",
        f"(synthetic samples, {cfg['num_modes']} PCs, {cfg['pixels_across']} px, delay "
        f"{cfg['delay_frames']} frames, magnitudes {cfg['magnitudes_v'][0]:g} to "
        f"{cfg['magnitudes_v'][-1]:g}, above-Nyquist treatment '{cfg['above_nyquist']}').",
        "Contrasts use the STAND-IN contrast model unless the optics model was supplied"
        f" (here: {'STAND-IN' if summary['contrast']['stand_in'] else 'coronagraph model'}).",
        "",
        "| claim | paper | this model | comment |",
        "|---|---|---|---|",
    ]
    lines += [f"| {c} | {p} | {m} | {n} |" for c, p, m, n in build_rows(summary)]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--results", type=Path, default=Path("results/analytic"),
                        help="folder holding summary.json from eclips_analysis.sweeps")
    parser.add_argument("--output", type=Path, default=DEFAULT_OUTPUT)
    args = parser.parse_args(argv)
    summary_path = args.results / "summary.json"
    if not summary_path.exists():
        raise SystemExit(f"{summary_path} not found: run python -m eclips_analysis.sweeps first")
    args.output.write_text(render(json.loads(summary_path.read_text())))
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
