"""How late this machine wakes a thread that sleeps to a loop's deadlines (cyclictest in Python).

Run::

    ./eclips exec python benchmarks/wakeup_latency.py                      # 1 kHz, 60 s, normal scheduler
    ./eclips exec python benchmarks/wakeup_latency.py --realtime-priority 40
    ./eclips exec python benchmarks/wakeup_latency.py --rate-hz 250 --duration-s 120

A thread on each CPU sleeps to the deadlines of a ``--rate-hz`` loop (absolute
times from the start, as the telescope node books its frames) and notes how late
it woke. It does nothing else: the lateness is the machine's (hypervisor, kernel,
other users of the cores), not the emulator's. The same measurement runs once
under the normal scheduler (CFS) and once under ``SCHED_FIFO`` when
``--realtime-priority`` is given, each the other's baseline.

The loop skips a WFS frame that reaches the RTC more than ``max_frame_age_frames``
(10 by default) after its exposure ended. A wake-up later than that budget
therefore costs the loop frames however little CPU a frame needs. So, beside
the percentiles, the script prints the frames such stalls alone would cost at
this rate (:func:`frames_past_budget`). It also prints the highest rate whose
budget covers the longest stall seen, ``budget_frames / longest stall``. That is
the ceiling this machine puts on any loop that must lose no frame over the run,
whatever its code.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np

THRESHOLDS_MS = (1, 2, 5, 10, 20, 50)


def frames_past_budget(lateness_s: np.ndarray, period_s: float, budget_frames: float) -> int:
    """Frames a loop at ``period_s`` would skip because of these wake-ups alone.

    A wake-up ``L`` late delays the frames due during it. The frame due at the
    start of the stall is ``L`` old when the loop resumes, the next ``L - period_s``,
    and so on. Those older than ``budget_frames * period_s`` are skipped: the
    frames due in the first ``L - budget`` of the stall. Stalls are counted once:
    the wake-ups a stall made late (the ones due during it) are not stalls of
    their own, so only a wake-up later than the one before it by more than a
    period counts.
    """
    lateness_s = np.asarray(lateness_s, dtype=float)
    if lateness_s.ndim != 1:
        raise ValueError(f"lateness_s must be 1-D, got shape {lateness_s.shape}")
    if not period_s > 0 or not budget_frames >= 0:
        raise ValueError(f"period_s must be > 0 and budget_frames >= 0, got {period_s}, {budget_frames}")
    budget_s = budget_frames * period_s
    lost = 0
    previous_s = 0.0
    for late_s in lateness_s:
        # The wake-ups after a stall are late by the remainder of the stall: part of the same one.
        if late_s > budget_s and late_s > previous_s + period_s:
            lost += math.ceil((late_s - budget_s) / period_s - 1e-9)  # 1e-9: rounding of exact multiples
        previous_s = late_s
    return lost


def lateness_summary(lateness_s: np.ndarray, period_s: float, budget_frames: float) -> dict:
    """Percentiles, counts past thresholds and the frames past the loop's budget, in ms and frames."""
    lateness_s = np.asarray(lateness_s, dtype=float)
    if lateness_s.size == 0:
        raise ValueError("no wake-ups to summarize")
    ms = lateness_s * 1e3
    longest_s = float(lateness_s.max())
    return {
        "wakeups": int(lateness_s.size),
        "p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99)),
        "p99_9_ms": float(np.percentile(ms, 99.9)), "max_ms": float(ms.max()),
        "over_ms": {str(t): int(np.count_nonzero(ms > t)) for t in THRESHOLDS_MS},
        "frames_past_budget": frames_past_budget(lateness_s, period_s, budget_frames),
        # The highest rate whose budget (budget_frames periods) is longer than the longest stall.
        "max_rate_covering_longest_hz": (budget_frames / longest_s) if longest_s > 0 else math.inf,
    }


def _sleeper(cpu: int, priority: int, deadlines_s: np.ndarray, out: np.ndarray, errors: list) -> None:
    try:
        os.sched_setaffinity(0, {cpu})
        if priority:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        for i, deadline_s in enumerate(deadlines_s):
            wait_s = deadline_s - time.time()
            if wait_s > 0:
                time.sleep(wait_s)
            out[i] = time.time() - deadline_s
    except Exception as error:  # noqa: BLE001  (reported by the main thread)
        errors.append(f"CPU {cpu}: {type(error).__name__}: {error}")


def _steal_jiffies() -> tuple[int, int]:
    with open("/proc/stat") as stat:
        fields = [int(v) for v in stat.readline().split()[1:]]
    return fields[7], sum(fields)


def measure(rate_hz: float, duration_s: float, priority: int) -> dict:
    """One run: a sleeper per CPU of this process's affinity, at ``priority`` (0: CFS)."""
    period_s = 1.0 / rate_hz
    count = int(round(duration_s * rate_hz))
    cpus = sorted(os.sched_getaffinity(0))
    start_s = time.time() + 0.2
    deadlines_s = start_s + period_s * np.arange(1, count + 1)
    results = {cpu: np.full(count, np.nan) for cpu in cpus}
    errors: list = []
    steal0, total0 = _steal_jiffies()
    threads = [threading.Thread(target=_sleeper, args=(cpu, priority, deadlines_s, results[cpu], errors),
                                name=f"sleeper-{cpu}") for cpu in cpus]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    steal1, total1 = _steal_jiffies()
    if errors:
        raise RuntimeError("; ".join(errors))
    return {"priority": priority, "cpus": {str(cpu): results[cpu] for cpu in cpus},
            "steal_percent": 100.0 * (steal1 - steal0) / max(1, total1 - total0)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rate-hz", type=float, default=1000.0, help="the loop rate whose deadlines are slept to")
    parser.add_argument("--duration-s", type=float, default=60.0, help="each run's length")
    parser.add_argument("--budget-frames", type=float, default=10.0,
                        help="the RTC's max_frame_age_frames: frames older than this are skipped")
    parser.add_argument("--realtime-priority", type=int, default=0,
                        help="also run under SCHED_FIFO at this priority (1..98); 0: CFS only")
    parser.add_argument("--output", type=Path, default=Path("runs/wakeup_latency.json"))
    args = parser.parse_args(argv)
    if not args.rate_hz > 0 or not args.duration_s > 0:
        parser.error("--rate-hz and --duration-s must be > 0")
    if not 0 <= args.realtime_priority <= 98:
        parser.error("--realtime-priority must be in 0..98")
    period_s = 1.0 / args.rate_hz
    priorities = [0] + ([args.realtime_priority] if args.realtime_priority else [])
    print(f"wakeup_latency: {args.rate_hz:g} Hz deadlines for {args.duration_s:g} s on each of CPUs "
          f"{sorted(os.sched_getaffinity(0))}; budget {args.budget_frames:g} frames = "
          f"{args.budget_frames * period_s * 1e3:.3g} ms")
    report = {"rate_hz": args.rate_hz, "duration_s": args.duration_s, "budget_frames": args.budget_frames,
              "runs": []}
    header = (f"{'scheduler':<14}{'CPU':>4}{'p50 ms':>9}{'p99 ms':>9}{'p99.9 ms':>10}{'max ms':>9}"
              + "".join(f"{'>' + str(t) + 'ms':>8}" for t in THRESHOLDS_MS) + f"{'lost':>7}{'ceiling Hz':>12}")
    print(header)
    for priority in priorities:
        try:
            run = measure(args.rate_hz, args.duration_s, priority)
        except PermissionError as error:
            print(f"SCHED_FIFO {priority}: refused ({error}); the process needs CAP_SYS_NICE or an rtprio limit")
            return 2
        scheduler = f"FIFO {priority}" if priority else "CFS"
        entry = {"scheduler": scheduler, "steal_percent": run["steal_percent"], "cpus": {}}
        for cpu, lateness_s in run["cpus"].items():
            summary = lateness_summary(lateness_s, period_s, args.budget_frames)
            entry["cpus"][cpu] = summary
            print(f"{scheduler:<14}{cpu:>4}{summary['p50_ms']:>9.3f}{summary['p99_ms']:>9.3f}"
                  f"{summary['p99_9_ms']:>10.3f}{summary['max_ms']:>9.2f}"
                  + "".join(f"{summary['over_ms'][str(t)]:>8}" for t in THRESHOLDS_MS)
                  + f"{summary['frames_past_budget']:>7}{summary['max_rate_covering_longest_hz']:>12.0f}")
        print(f"{'':<14}steal {run['steal_percent']:.1f} % of the machine's time during the run")
        report["runs"].append(entry)
    print(f"lost: frames a {args.rate_hz:g} Hz loop would skip for these stalls alone (older than the budget); "
          "ceiling: the highest rate whose budget covers the longest stall")
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(report, indent=2))
    print(f"wakeup_latency: wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
