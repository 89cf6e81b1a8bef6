"""The transient a controller swap leaves, in the sampled-loop model, for two ways of loading the past.

This replays a recorded run's pseudo-open-loop telemetry (disturbance plus WFS noise,
controller-independent) through the sampled loop of ``transfer.py`` (plant
``LoopModel.discrete_plant``): the run's fixed controllers until ``--swap-s``, then the
controller learned on the telemetry before it (as the RTC learns it), its past loaded either

- ``own``: the past the new controller would have made on the same POL
  (``ArmaBank.load_pol_history``: ``C = (N/D) POL`` over the new loop's settling span,
  ``ArmaBank.settling_frames``, ``M = POL - p * C``), what the RTC does, or
- ``measured``: the measurements and commands the loop made (``ArmaBank.load_history``),
  what the RTC did before 2026-12-21,

and prints, per way, the largest frame residual of any mode in the ``--after-s`` after the
swap and the mean rms over the modes from 0.1 s after it; beside them the fixed controllers
run on without a swap (the baseline).

    ./eclips exec python benchmarks/swap_transient.py \\
        runs/controller_comparison/c_integrator_1000hz_mv+0_32px_10modes_delay1.5_20s_seed1_lockstep

Flags: ``--kind`` (lqg; learned_predictor, adaptive_integrator), ``--swap-s`` (2), ``--after-s``
(0.3), ``--output`` (JSON, optional).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import yaml

from eclips_analysis.runs import load_run
from eclips_rtc.controllers import ArmaBank
from eclips_rtc.learning import LearningConfig, learn_controller
from eclips_rtc.rtc import ControllerSet
from eclips_rtc.transfer import LoopModel


def replay(pol_m: np.ndarray, loop: LoopModel, fixed: ArmaBank, swap: tuple | None) -> np.ndarray:
    """Frame residuals (N, K) of the sampled loop on ``pol_m``; ``swap`` = (frame, bank, way) or None."""
    plant = loop.discrete_plant()
    bank = fixed
    commands = np.zeros_like(pol_m)
    measurements = np.zeros_like(pol_m)
    for k in range(pol_m.shape[0]):
        if swap is not None and k == swap[0]:
            bank = swap[1]
            if swap[2] == "measured":
                bank.load_history(measurements[:k], commands[:k])
            else:
                bank.load_pol_history(pol_m[max(0, k - bank.settling_frames(loop)):k], plant)
        measurements[k] = pol_m[k] - sum(plant[j] * commands[k - j] for j in range(1, plant.size) if k >= j)
        commands[k] = bank.update(measurements[k])
    return measurements


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--kind", default="lqg")
    parser.add_argument("--swap-s", type=float, default=2.0)
    parser.add_argument("--after-s", type=float, default=0.3)
    parser.add_argument("--output", type=Path)
    args = parser.parse_args(argv)
    params = yaml.safe_load((args.run_dir / "params.yaml").read_text())
    shared, rtc = params["/**"]["ros__parameters"], params["rtc"]["ros__parameters"]
    rate_hz = float(shared["rate_hz"])
    loop = LoopModel(rate_hz, float(shared["delay_frames"]))
    controllers = ControllerSet.load(args.run_dir / "controllers.npz")
    pol = load_run(args.run_dir / "bag").records["pseudo_open_loop"].coefficients_m
    swap_frame, after = int(round(args.swap_s * rate_hz)), int(round(args.after_s * rate_hz))
    if swap_frame + after > pol.shape[0]:
        raise SystemExit(f"{args.run_dir}: {pol.shape[0]} frames of telemetry, {swap_frame + after} needed")
    pol = pol[:swap_frame + after]
    fixed = controllers.bank(loop)
    config = LearningConfig(args.kind, swap_frame, rtc["predictor_order"], None, rtc["lqg_max_lines"])
    a, b = learn_controller(config, pol[:swap_frame], loop, fixed=(fixed.a, fixed.b))
    settle = swap_frame + int(round(0.1 * rate_hz))
    rows = []
    for way in ("no swap", "measured", "own"):
        swap = None if way == "no swap" else (swap_frame, ArmaBank(a, b, loop), way)
        residual = replay(pol, loop, controllers.bank(loop), swap)
        rows.append({"past": way, "max_abs_residual_m": float(np.abs(residual[swap_frame:]).max()),
                     "worst_mode": int(np.abs(residual[swap_frame:]).max(axis=0).argmax()),
                     "mean_rms_after_m": float(residual[settle:].std(axis=0).mean())})
    print(f"{args.run_dir.name}: {args.kind} learned on {args.swap_s:g} s, swapped in at frame {swap_frame}; "
          f"sampled-loop replay of the recorded POL for {args.after_s:g} s after")
    print(f"{'past loaded':>12} {'max |residual| pm':>18} {'worst mode':>10} {'mean rms from +0.1 s, pm':>25}")
    for row in rows:
        print(f"{row['past']:>12} {row['max_abs_residual_m'] * 1e12:18.1f} {row['worst_mode']:>10} "
              f"{row['mean_rms_after_m'] * 1e12:25.2f}")
    if args.output:
        args.output.write_text(json.dumps({"run_dir": str(args.run_dir), "kind": args.kind, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
