"""CPU time of a controller swap in the RTC's frame callback, by part, for a learned bank.

A swap (``RtcNode._take_update``) runs between two frames, in the callback of the frame it
comes with: the new loop's settling span (``ArmaBank.settling_frames``), its own past on that
span of POL (``ArmaBank.load_pol_history``) and the swap itself (``ModalRtc.swap_controllers``,
which takes each mode's measurement noise gain for the divergence detector). The bank's pole
radii and noise gains are computed where it is built, with its pole check (in real time the
learner's worker process): timed apart here, with the settling span computed from scratch
(``pole_radius`` per mode, as the callback did before) as the baseline. This learns the bank
as the RTC does (``learn_controller`` on the last ``learning_window_s`` of a recorded run's POL,
its fixed controllers as the reference), then times each part ``--repeats`` times (median and
max, ``time.perf_counter``), beside the frame period.

    ./eclips exec python benchmarks/bench_swap_compute.py \\
        runs/controller_comparison/b_integrator-lqg_1000hz_mv+0_32px_10modes_delay1.5_20s_seed1_lockstep

Flags: ``--kind`` (lqg; learned_predictor, adaptive_integrator), ``--window-s`` (10),
``--repeats`` (50).
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import yaml

from eclips_analysis.runs import load_run
from eclips_rtc.learning import LearningConfig, learn_controller
from eclips_rtc.controllers import ArmaBank
from eclips_rtc.rtc import ControllerSet, ModalRtc
from eclips_rtc.transfer import LoopModel, pole_radius
from eclips_wfs.calibration import Calibration


def timed_ms(function, repeats: int) -> tuple[float, float]:
    """Median and max wall time [ms] of ``function()`` over ``repeats`` calls."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return float(np.median(times) * 1e3), float(np.max(times) * 1e3)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--kind", default="lqg")
    parser.add_argument("--window-s", type=float, default=10.0)
    parser.add_argument("--repeats", type=int, default=50)
    args = parser.parse_args(argv)
    params = yaml.safe_load((args.run_dir / "params.yaml").read_text())
    shared, rtc_params = params["/**"]["ros__parameters"], params["rtc"]["ros__parameters"]
    loop = LoopModel(float(shared["rate_hz"]), float(shared["delay_frames"]))
    fixed = ControllerSet.load(args.run_dir / "controllers.npz").bank(loop)
    pol = load_run(args.run_dir / "bag").records["pseudo_open_loop"].coefficients_m
    window = pol[-int(round(args.window_s * loop.rate_hz)):]
    config = LearningConfig(args.kind, window.shape[0], rtc_params["predictor_order"], None,
                            rtc_params["lqg_max_lines"])
    a, b = learn_controller(config, window, loop, fixed=(fixed.a, fixed.b))
    bank = ArmaBank(a, b, loop)
    plant = loop.discrete_plant()
    span = bank.settling_frames(loop)
    recent = window[-min(span, window.shape[0]):]
    rtc = ModalRtc(Calibration.load(rtc_params["calibration_file"]), fixed, loop)
    parts = {
        "in the worker: the bank, its poles and noise gains": lambda: ArmaBank(a, b, loop),
        "baseline: pole radii from scratch (pole_radius)":
            lambda: [pole_radius(loop, a[m], b[m]) for m in range(a.shape[0])],
        "callback: settling span (settling_frames)": lambda: bank.settling_frames(loop),
        "callback: own past on the span (load_pol_history)": lambda: bank.load_pol_history(recent, plant),
        "callback: swap (ModalRtc.swap_controllers)": lambda: rtc.swap_controllers(bank, recent),
    }
    print(f"{args.run_dir.name}: {args.kind} learned on the last {args.window_s:g} s, {a.shape[0]} modes, "
          f"a {a.shape[1]} / b {b.shape[1]} coefficients, settling span {span} frames; "
          f"frame period {1e3 / loop.rate_hz:g} ms; {args.repeats} repeats")
    results = {name: timed_ms(part, args.repeats) for name, part in parts.items()}
    for name, (median_ms, max_ms) in results.items():
        print(f"  {name:52s} median {median_ms:7.3f} ms   max {max_ms:7.3f} ms")
    callback = (results["callback: settling span (settling_frames)"][0]
                + results["callback: swap (ModalRtc.swap_controllers)"][0])
    print(f"  in the frame callback (span + swap, which loads the past): median {callback:.3f} ms, "
          f"{callback / (1e3 / loop.rate_hz):.2f} frame")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
