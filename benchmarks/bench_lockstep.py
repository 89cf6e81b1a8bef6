"""Lockstep speed of the recorded loop in each deployment, and whether they record the same bytes.

Run::

    ./eclips exec python benchmarks/bench_lockstep.py            # the demo's configuration
    ./eclips exec python benchmarks/bench_lockstep.py --deployments 'composed;processes' --duration-s 2
    ./eclips exec python benchmarks/bench_lockstep.py --deployments composed --rounds 5

Each deployment runs the demo's loop (``eclips_loop`` with the RunSpec defaults:
sample B, 1 kHz, 128 px grid, 64 px WFS, 10 modes, recorder on, lockstep) for
``--duration-s`` of simulated time, one after the other on this machine. From
each bag: frames per second of wall time (receive times of the first and last
command, which carries every frame's record), the mean and max time each node
spent in its callbacks per frame (its last LoopStatus: compute, encoding and
publishing), and, for a composed deployment, what is left of the frame period
once the callbacks are taken out (the executor and the intra-process delivery
that is not inside a callback). The recorded bytes of every topic that holds
no wall-clock time (commands, full frames) are compared with the ``processes``
deployment's, the reference of one process per node.

With ``--rounds N`` the deployments run N times in turn, each round's bytes compared
with that round's ``processes`` run, and the frames/s of each deployment are summed up
as the least, the median and the most of its rounds: on a shared machine one run's
figure can be off by a third.
"""
from __future__ import annotations

import argparse
import os
import statistics
import shutil
import subprocess
import sys
import time
from pathlib import Path

RATE_HZ = 1000.0


def run(deployment: str, args, run_dir: Path) -> dict:
    """One recorded lockstep run; its wall time, exit status and bag."""
    command = [sys.executable, "-m", "eclips_bringup.loop", "--deployment", deployment, "--duration-s",
               str(args.duration_s), "--rate-hz", str(RATE_HZ), "--grid-size-px", str(args.grid_size_px),
               "--pixels-across", str(args.pixels_across), "--run-dir", str(run_dir),
               "--bags-dir", str(args.bags_dir), "--cache-dir", str(args.cache_dir)]
    started_s = time.monotonic()
    result = subprocess.run(command, capture_output=True, text=True)
    return {"deployment": deployment, "exit": result.returncode, "wall_s": time.monotonic() - started_s,
            "bag": run_dir / "bag", "output": result.stdout + result.stderr}


def read_bag(bag: Path) -> dict:
    """Frames/s from the commands' receive times, the nodes' last statuses, and the bytes compared."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    from eclips_common.qos import TOPIC_COMMAND, TOPIC_STATUS, RECORDED_TOPICS
    compared = [t for t, (_, size) in RECORDED_TOPICS.items() if size == "large"] + [TOPIC_COMMAND]
    data = {topic: [] for topic in compared}
    command_ns, statuses = [], {}
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        for connection, bag_ns, raw in reader.messages():
            if connection.topic in data:
                data[connection.topic].append(bytes(raw))
                if connection.topic == TOPIC_COMMAND:
                    command_ns.append(bag_ns)
            elif connection.topic == TOPIC_STATUS:
                status = reader.deserialize(raw, connection.msgtype)
                statuses[status.node_name] = status
    frames = len(command_ns)
    rate = (frames - 1) / ((command_ns[-1] - command_ns[0]) * 1e-9) if frames > 1 else 0.0
    nodes = {name: {"mean_ms": s.processing_time_mean_s * 1e3, "max_ms": s.processing_time_max_s * 1e3,
                    "processed": s.frames_processed, "lost": s.frames_lost}
             for name, s in statuses.items() if name != "recorder"}
    return {"frames": frames, "frames_per_s": rate, "nodes": nodes, "bytes": data}


def run_round(deployments: list[str], args, round_dir: Path) -> dict:
    """Every deployment once; each result with its bytes compared to this round's ``processes`` run."""
    results = {}
    for i, deployment in enumerate(deployments):
        outcome = run(deployment, args, round_dir / f"run{i}")
        if outcome["exit"] != 0:
            print(f"{deployment}: exit {outcome['exit']}\n{outcome['output'][-3000:]}", flush=True)
            continue
        results[deployment] = {**outcome, **read_bag(outcome["bag"])}
        print(f"  {deployment}: {results[deployment]['frames_per_s']:.0f} frames/s", flush=True)
    reference = results.get("processes")
    for deployment, r in results.items():
        r["same"] = "reference" if deployment == "processes" else (
            "-" if reference is None else ("yes" if r["bytes"] == reference["bytes"] else "NO"))
    for r in results.values():
        del r["bytes"]   # up to 100 MB a run: a round's verdicts are all the later rounds need
    return results


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--deployments", default="composed;processes;telescope,wfs|rtc,dm",
                        help="deployments separated by ';' (groups as in --deployment of eclips_loop, "
                             "e.g. 'telescope,wfs|rtc,dm')")
    parser.add_argument("--duration-s", type=float, default=5.0, help="simulated time of each run")
    parser.add_argument("--rounds", type=int, default=1, help="runs of every deployment, in turn")
    parser.add_argument("--grid-size-px", type=int, default=128)
    parser.add_argument("--pixels-across", type=int, default=64)
    parser.add_argument("--work-dir", type=Path, default=Path("runs/bench_lockstep"))
    parser.add_argument("--bags-dir", type=Path, default=Path("bags"))
    parser.add_argument("--cache-dir", type=Path, default=Path("runs/cache"))
    args = parser.parse_args(argv)
    if args.rounds < 1:
        parser.error(f"--rounds must be >= 1, got {args.rounds}")
    deployments = [d.strip() for d in args.deployments.split(";") if d.strip()]
    if "processes" not in deployments:
        deployments.append("processes")     # the reference of the byte comparison
    shutil.rmtree(args.work_dir, ignore_errors=True)
    print(f"bench_lockstep: {', '.join(deployments)}; {args.duration_s:g} s at {RATE_HZ:g} Hz, grid "
          f"{args.grid_size_px} px, WFS {args.pixels_across} px, recorder on; load average "
          f"{os.getloadavg()[0]:.2f} on {os.cpu_count()} cores", flush=True)
    rounds = []
    for number in range(args.rounds):
        if args.rounds > 1:
            print(f"round {number + 1} of {args.rounds}", flush=True)
        rounds.append(run_round(deployments, args, args.work_dir / f"round{number}"))
    print(f"\n{'round':<6}{'deployment':<26}{'frames/s':>9}{'frames':>8}  {'same bytes as processes':<24}"
          f"callback ms per frame, mean (max): telescope / wfs / rtc / dm; composed: rest of the period [ms]")
    for number, results in enumerate(rounds, start=1):
        for deployment, r in results.items():
            nodes = r["nodes"]
            calls = " / ".join(f"{nodes[n]['mean_ms']:.3f} ({nodes[n]['max_ms']:.1f})" if n in nodes else "-"
                               for n in ("telescope", "wfs", "rtc", "dm"))
            rest = ""
            if deployment == "composed" and r["frames_per_s"]:
                # One thread runs every callback: the rest of the period is the executor's and the transport's.
                rest = f"; {1e3 / r['frames_per_s'] - sum(n['mean_ms'] for n in nodes.values()):.3f}"
            print(f"{number:<6}{deployment:<26}{r['frames_per_s']:>9.0f}{r['frames']:>8}  {r['same']:<24}{calls}{rest}")
    if args.rounds > 1:
        print(f"\n{'deployment':<26}frames/s over {args.rounds} rounds: least / median / most")
        for deployment in deployments:
            rates = [results[deployment]["frames_per_s"] for results in rounds if deployment in results]
            if rates:
                print(f"{deployment:<26}{min(rates):.0f} / {statistics.median(rates):.0f} / {max(rates):.0f}")
    complete = all(len(results) == len(deployments) for results in rounds)
    same = all(r["same"] in ("yes", "reference") for results in rounds for r in results.values())
    return 0 if complete and same else 1


if __name__ == "__main__":
    sys.exit(main())
