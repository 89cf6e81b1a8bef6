"""Does a controller swap cost a frame in real time? The learned RTC beside the fixed one, counted.

One invocation runs the recorded real-time loop (sample B, 100 Hz, M_V 0, 10 modes, 64 px grid,
32 px WFS, the ``composed`` deployment and the ``shm`` DDS transport of ``eclips_loop``) twice,
back to back, for ``--duration-s`` each: the baseline with the fixed controller, then the RTC
learning ``--learning`` (a fit every ``--update-period-s``, in its worker process; the default
``learning_window_s`` / ``learning_min_window_s`` stay). Every node keeps the wall-clock time of
each frame's events (``time_log_dir``, as in ``bench_loop.py``). For each run it prints and stores:

- from the nodes' final LoopStatus: frames published by the telescope, processed by the WFS, RTC
  and DM, and every node's lost / late / skipped counters;
- frames missing from the record: the recorder's own count and the bag's FRAME_GAP events;
- the CONTROLLER_UPDATE events of the bag: swaps ("swapped in") and refusals ("refused");
- from the time logs, per frame, over the run and around each swap (its WFS frame N, from the
  event's message: frames N-5..N+5): skipped (the WFS published it, the RTC sent no command),
  lost (published by the telescope, never applied by the DM, not skipped), late (applied more
  than half a frame after due, as the DM counts); and missing from the record (FRAME_GAP spans);
- the verdict "a swap cost no frame": at least one swap, and no frame lost, skipped or missing
  from the record in any swap's window (late frames are reported, not judged).

The frames never applied anywhere (lost or skipped; time logs) are listed with their time since the first frame, to
tell whether they go with the swaps or with the worker's fits (the worker process starts with
the RTC, before the loop closes).

    ./eclips exec python benchmarks/bench_controller_swap.py                 # 2 x 30 s
    ./eclips exec python benchmarks/bench_controller_swap.py --duration-s 10 --learning lqg

Flags: ``--duration-s`` (30), ``--learning`` (learned_predictor; lqg, adaptive_integrator),
``--update-period-s`` (1.0), ``--window-frames`` (5: the +- around a swap), ``--pixels-across``
(32), ``--grid-size-px`` (64), ``--output`` (runs/bench_controller_swap.json), ``--work-dir``
(runs/bench_controller_swap: the two run folders, bags included), ``--bags-dir``, ``--cache-dir``.
"""
from __future__ import annotations

import argparse
import json
import re
import shutil
import time
from pathlib import Path

import numpy as np
import yaml

import loop_stats
from bench_loop import STOP_TIMEOUT_S
from eclips_analysis.loop_events import EventKind
from eclips_analysis.runs import load_run
from eclips_bringup.loop import deployment_of
from eclips_bringup.monitor import StatusMonitor
from eclips_bringup.prepare import RunSpec, prepare_run
from eclips_bringup.supervisor import Supervisor
from eclips_common.isolation import allocate_domain_id, environment_set, isolated_environment, transport_environment
from eclips_common.param_file import ParameterFile, read_parameter_file
from eclips_common.timing_log import load_time_log
from eclips_rtc.learning import LEARNED_KINDS

SWAP_FRAME = re.compile(r"swapped in at WFS frame (\d+)")
LOOP_NODES = ("telescope", "wfs", "rtc", "dm")
STARTUP_TIMEOUT_S = 120.0


def prepare(args, learning: str, run_dir: Path) -> tuple[RunSpec, Path]:
    """The run folder of one run; a learned run's RTC fits every ``--update-period-s``."""
    shutil.rmtree(run_dir, ignore_errors=True)
    spec = RunSpec(sample="B", magnitude_v=0.0, rate_hz=100.0, num_modes=10, pixels_across=args.pixels_across,
                   grid_size_px=args.grid_size_px, duration_s=args.duration_s, timing="realtime", record=True,
                   time_log_dir=str((run_dir / "timing").resolve()), learning=learning)
    params_file = prepare_run(spec, run_dir, args.bags_dir, args.cache_dir)
    if learning:
        params = read_parameter_file(params_file).sections
        params["rtc"]["learning_update_period_s"] = float(args.update_period_s)
        params_file.write_text(yaml.safe_dump(ParameterFile(params).to_document(), sort_keys=False))
    return spec, params_file


def run(params_file: Path, transport: str, duration_s: float) -> tuple[str, dict]:
    """Run the loop of ``params_file`` to its end; (outcome, final LoopStatus of every node)."""
    domain_id = allocate_domain_id()
    supervisor = Supervisor(deployment_of(str(params_file)), str(params_file),
                            isolated_environment(domain_id, transport=transport), stop_timeout_s=STOP_TIMEOUT_S)
    with environment_set(transport_environment(transport)):
        monitor = StatusMonitor(domain_id)
    outcome = "finished"
    started_s = time.monotonic()
    try:
        supervisor.start()
        while not monitor.finished():
            if supervisor.failed():
                outcome = f"node(s) exited during the run: {supervisor.failed()}"
                break
            if time.monotonic() - started_s > STARTUP_TIMEOUT_S + 2 * duration_s:
                outcome = "did not finish in time"
                break
            time.sleep(0.25)
        time.sleep(0.2)  # the DM applies the last command 1.5 frames after its exposure end
    finally:
        monitor.stopping()
        exits = supervisor.stop()
        time.sleep(0.3)  # the nodes publish their final counters as they stop
        monitor.close()
    if monitor.opened is not None:
        outcome += f"; the RTC opened the loop: {monitor.opened.message}"
    if any(code not in (0, -2) for code in exits.values()):
        outcome += f"; exit statuses {exits}"
    return outcome, dict(monitor.latest)


def frame_sets(logs: dict, rate_hz: float) -> dict:
    """Per-frame outcomes from the time logs (sorted frame indices): ``unanswered`` (published by the
    telescope, up to the last frame the DM applied, never applied), of them ``skipped`` (the WFS
    published it, the RTC sent no command) and ``lost`` (the rest), and ``late`` (applied late)."""
    published = loop_stats.event(logs, "telescope", "exposure_end")[0]
    applied = loop_stats.event(logs, "dm", "applied")
    answerable = published[published <= (applied[0].max() if applied[0].size else -1)]
    unanswered = answerable[~np.isin(answerable, applied[0])]
    # Not from the RTC's "received": a frame it drains from its queue and skips is never marked.
    skipped = np.setdiff1d(loop_stats.event(logs, "wfs", "published")[0],
                           loop_stats.event(logs, "rtc", "published")[0])
    due_frames, lateness_s = loop_stats.delays_s(loop_stats.event(logs, "dm", "due"), applied)
    return {"lost": np.setdiff1d(unanswered, skipped), "late": due_frames[lateness_s > 0.5 / rate_hz],
            "skipped": skipped[skipped <= answerable.max(initial=-1)], "unanswered": unanswered}


def in_window(frames: np.ndarray, lo: int, hi: int) -> list[int]:
    return [int(f) for f in frames if lo <= f <= hi]


def measure(args, name: str, learning: str) -> dict:
    run_dir = args.work_dir / name
    spec, params_file = prepare(args, learning, run_dir)
    print(f"{name}: {spec.name()}, running {args.duration_s:g} s ...", flush=True)
    outcome, status = run(params_file, spec.dds_transport, args.duration_s)
    result = {"outcome": outcome, "run_dir": str(run_dir), "learning": learning,
              "update_period_s": args.update_period_s if learning else None,
              "published": status["telescope"].frames_processed if "telescope" in status else None,
              "processed": {n: status[n].frames_processed for n in LOOP_NODES[1:] if n in status},
              "nodes": {n: {"lost": s.frames_lost, "late": s.frames_late, "skipped": s.frames_skipped}
                        for n, s in sorted(status.items())},
              "missing_from_record": status["recorder"].frames_lost if "recorder" in status else None}
    bag = load_run(run_dir / "bag")
    gaps = [e for e in bag.events if e.kind is EventKind.FRAME_GAP]
    updates = [e.message for e in bag.events if e.kind is EventKind.CONTROLLER_UPDATE]
    result["frame_gaps"] = [{"topic": e.topic, "first": e.first_missing_frame, "last": e.last_missing_frame}
                            for e in gaps]
    result["frame_gap_frames"] = sum(e.missing_frames for e in gaps)
    result["swaps"] = sum("swapped in" in m for m in updates)
    result["refusals"] = sum("refused" in m for m in updates)
    result["refusal_messages"] = [m for m in updates if "refused" in m]
    logs = {n: load_time_log(run_dir / "timing" / f"{n}.npz") for n in LOOP_NODES}
    frames = frame_sets(logs, spec.rate_hz)
    first_frame = int(loop_stats.event(logs, "telescope", "exposure_end")[0][0])
    unanswered = frames.pop("unanswered")
    result["unanswered_frames"] = [{"frame": int(f), "t_s": round((int(f) - first_frame) / spec.rate_hz, 2)}
                                   for f in unanswered[:200]]
    result["time_log_counts"] = {kind: int(v.size) for kind, v in frames.items()}
    windows = []
    for message in updates:
        match = SWAP_FRAME.search(message)
        if not match:
            continue
        n = int(match.group(1))
        lo, hi = n - args.window_frames, n + args.window_frames
        missing = sorted({f for e in gaps for f in range(max(lo, e.first_missing_frame),
                                                          min(hi, e.last_missing_frame) + 1)})
        windows.append({"frame": n, "t_s": round((n - first_frame) / spec.rate_hz, 2),
                        **{kind: in_window(v, lo, hi) for kind, v in frames.items()}, "missing": missing})
    result["swap_windows"] = windows
    result["swap_cost_no_frame"] = bool(windows) and not any(w["lost"] or w["skipped"] or w["missing"]
                                                             for w in windows)
    return result


def report(runs: dict, window: int) -> None:
    names = list(runs)

    def row(label, value):
        print(f"  {label:<44}" + "".join(f"{str(value(runs[n])):>20}" for n in names))

    print("\n  " + " " * 44 + "".join(f"{n:>20}" for n in names))
    row("outcome", lambda r: "finished" if r["outcome"] == "finished" else "SEE JSON")
    row("frames published (telescope)", lambda r: r["published"])
    for node in LOOP_NODES[1:]:
        row(f"frames processed ({node})", lambda r, node=node: r["processed"].get(node))
    for node in LOOP_NODES + ("recorder",):
        row(f"{node}: lost / late / skipped", lambda r, node=node: "/".join(
            str(r["nodes"].get(node, {}).get(k, "-")) for k in ("lost", "late", "skipped")))
    row("missing from record (recorder / FRAME_GAP)", lambda r: f"{r['missing_from_record']} / "
                                                              f"{r['frame_gap_frames']}")
    row("loop lost / late / skipped (time logs)", lambda r: "/".join(
        str(r["time_log_counts"][k]) for k in ("lost", "late", "skipped")))
    row("controller swaps / refusals", lambda r: f"{r['swaps']} / {r['refusals']}")
    row(f"within +-{window} frames of a swap: lost/late/skip/miss", lambda r: "/".join(
        str(sum(len(w[k]) for w in r["swap_windows"])) for k in ("lost", "late", "skipped", "missing")))
    for name, r in runs.items():
        if r["outcome"] != "finished":
            print(f"  {name}: {r['outcome']}")
        if r["unanswered_frames"]:
            print(f"  {name}: frames never applied (s since the first frame): "
                  + ", ".join(f"{f['frame']} ({f['t_s']})" for f in r["unanswered_frames"][:30]))
        costly = [w for w in r["swap_windows"] if w["lost"] or w["late"] or w["skipped"] or w["missing"]]
        for w in costly:
            print(f"  {name}: swap at frame {w['frame']} ({w['t_s']} s): lost {w['lost']}, late {w['late']}, "
                  f"skipped {w['skipped']}, missing {w['missing']}")
        if r["learning"]:
            swaps = ", ".join(f"{w['frame']} ({w['t_s']})" for w in r["swap_windows"])
            print(f"  {name}: swaps at frame (s): {swaps}")
            verdict = "yes" if r["swap_cost_no_frame"] else ("no swap happened" if not r["swap_windows"] else "NO")
            print(f"  {name}: a swap cost no frame: {verdict}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration-s", type=float, default=30.0, help="each run's length")
    parser.add_argument("--learning", choices=LEARNED_KINDS, default="learned_predictor")
    parser.add_argument("--update-period-s", type=float, default=1.0, help="learning_update_period_s")
    parser.add_argument("--window-frames", type=int, default=5, help="frames either side of a swap judged")
    parser.add_argument("--pixels-across", type=int, default=32)
    parser.add_argument("--grid-size-px", type=int, default=64)
    parser.add_argument("--output", type=Path, default=Path("runs/bench_controller_swap.json"))
    parser.add_argument("--work-dir", type=Path, default=Path("runs/bench_controller_swap"))
    parser.add_argument("--bags-dir", type=Path, default=Path("bags"))
    parser.add_argument("--cache-dir", type=Path, default=Path("runs/cache"))
    args = parser.parse_args(argv)
    runs = {}
    for name, learning in (("baseline", ""), ("learned", args.learning)):
        runs[name] = measure(args, name, learning)
    report(runs, args.window_frames)
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps({"args": {k: str(v) if isinstance(v, Path) else v
                                                for k, v in vars(args).items()}, "runs": runs}, indent=2))
    print(f"\nwritten {args.output}")
    learned = runs["learned"]
    return 0 if learned["swap_cost_no_frame"] and learned["outcome"] == "finished" else 1


if __name__ == "__main__":
    raise SystemExit(main())
