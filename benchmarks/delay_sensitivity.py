"""How far off its delay does a learned controller stay stable? Largest closed-loop pole modulus per delay.

Learned controllers are tuned to the loop's delay. This fits them, as the RTC does
(``eclips_rtc.learning.learn_controller``), on the first seconds of a recorded run's
pseudo-open-loop telemetry, and prints, for each delay, the largest closed-loop pole
modulus over the controlled modes (``transfer.pole_radius``: stable below 1). Beside them,
in the same run, the run's fixed controllers (its ``controllers.npz``, e.g. the optimised
integrator): the baseline.

    ./eclips exec python benchmarks/delay_sensitivity.py \\
        runs/controller_comparison/b_integrator_100hz_mv+0_32px_10modes_delay1.5_20s_seed1_lockstep

The run folder is any lockstep or real-time run whose bag holds ``pseudo_open_loop``
(e.g. one of ``python -m eclips_bringup.controller_comparison``'s). Flags: ``--fit-s``
(seconds of telemetry for each fit, default ``2.5,10``), ``--delays`` (frames, default
``1,1.5,1.75,2,2.5``), ``--kinds`` (``learned_predictor,lqg``), ``--output`` (JSON, optional).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import yaml

from eclips_analysis.runs import load_run
from eclips_rtc.learning import LearningConfig, learn_controller
from eclips_rtc.rtc import ControllerSet
from eclips_rtc.transfer import LoopModel, pole_radius


def largest_pole(a: np.ndarray, b: np.ndarray, loop: LoopModel) -> float:
    """Largest closed-loop pole modulus over the modes with a controller (any ``a`` nonzero)."""
    return max(pole_radius(loop, a[m], b[m]) for m in range(a.shape[0]) if np.any(a[m] != 0))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--fit-s", default="2.5,10")
    parser.add_argument("--delays", default="1,1.5,1.75,2,2.5")
    parser.add_argument("--kinds", default="learned_predictor,lqg")
    parser.add_argument("--output", type=Path)
    args = parser.parse_args(argv)
    params = yaml.safe_load((args.run_dir / "params.yaml").read_text())
    shared, rtc = params["/**"]["ros__parameters"], params["rtc"]["ros__parameters"]
    rate_hz, nominal = float(shared["rate_hz"]), float(shared["delay_frames"])
    loop = LoopModel(rate_hz, nominal)
    fixed = ControllerSet.load(args.run_dir / "controllers.npz").bank(loop)
    pol = load_run(args.run_dir / "bag").records["pseudo_open_loop"].coefficients_m
    delays = [float(d) for d in args.delays.split(",")]
    rows = [{"controller": "fixed (controllers.npz)", "fit_s": None,
             "radius": [largest_pole(fixed.a, fixed.b, LoopModel(rate_hz, d)) for d in delays]}]
    for kind in args.kinds.split(","):
        for fit_s in (float(s) for s in args.fit_s.split(",")):
            frames = int(round(fit_s * rate_hz))
            if frames > pol.shape[0]:
                raise SystemExit(f"{args.run_dir}: {pol.shape[0]} frames of telemetry, {frames} asked for")
            config = LearningConfig(kind, frames, rtc["predictor_order"], None, rtc["lqg_max_lines"])
            a, b = learn_controller(config, pol[:frames], loop, fixed=(fixed.a, fixed.b))
            rows.append({"controller": kind, "fit_s": fit_s,
                         "radius": [largest_pole(a, b, LoopModel(rate_hz, d)) for d in delays]})
    print(f"{args.run_dir.name}: {rate_hz:g} Hz, nominal delay {nominal:g} frames; largest closed-loop pole "
          f"modulus over the controlled modes (stable < 1)")
    print(f"{'controller':>26} {'fit s':>6} " + " ".join(f"{d:>7g}" for d in delays))
    for row in rows:
        fit = "" if row["fit_s"] is None else f"{row['fit_s']:g}"
        print(f"{row['controller']:>26} {fit:>6} " + " ".join(f"{r:7.3f}" for r in row["radius"]))
    if args.output:
        args.output.write_text(json.dumps({"run_dir": str(args.run_dir), "delays_frames": delays, "rows": rows},
                                          indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
