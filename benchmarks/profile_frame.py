"""Where one frame's CPU goes, in real time or in lockstep: a sampling profile of the loop's process, per stage.

Run::

    ./eclips exec pip install py-spy                          # once: the sampler (not a dependency)
    ./eclips exec python benchmarks/profile_frame.py          # composed, 1 kHz, 64 px grid and WFS
    ./eclips exec python benchmarks/profile_frame.py --rate-hz 234 --profile-s 20
    ./eclips exec python benchmarks/profile_frame.py --timing lockstep --grid-size-px 128   # the demo's

The loop runs as ``eclips_loop`` starts it (sample B, integrator on 10 modes,
M_V = 0, recorder on unless ``--no-record``, ``--deployment composed``), in real time or in lockstep
(``--timing``; a lockstep run is stopped by SIGINT once profiled); after
``--warmup-s`` the process of the loop's nodes is sampled by py-spy for
``--profile-s`` (``--nonblocking``: the process is never stopped, so the
profile does not slow what it measures). py-spy keeps only the samples of a
thread that is on a CPU (not waiting for a timer, a lock or the GIL). Each is
given to the innermost stage on its stack (``STAGES``: physics, the messages'
encoding, checks and delivery, the nodes' own Python); a sample whose stack
has none goes to ``other``. A thread's CPU a frame is the kernel's count
(``/proc/<pid>/task/<tid>/stat``) over the profile window divided by the frames
in it (real time: rate x window; lockstep: the commands the recorder received
in the window); the stages split it in the proportions of the thread's samples. The physics rows can be set beside
``benchmarks/bench_frame_compute.py``, which times the same objects with no
node around them.
"""
from __future__ import annotations

import argparse
import collections
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

#: (stage, function names of py-spy's frames): the innermost match on a stack takes the sample.
STAGES = (
    ("WFS: detector noise (photon, read)", ("ZwfsDetector.add_noise",)),
    ("WFS: ZWFS intensity and binning", ("ZwfsDetector.normalized_image",)),
    ("WFS: DM mean over the exposure", ("ModalDmHistory.mean_opd_m", "DmHistory.mean_opd_m")),
    ("WFS: exposure, rest (noise seed, residual)", ("ExposureModel.expose",)),
    ("WFS: ground-truth projection", ("PcaBasis.project",)),
    ("telescope: exposure-averaged OPD", ("TelescopeSource.",)),
    ("RTC: estimate", ("ModalRtc.estimate",)),
    ("RTC: control", ("ModalRtc.control",)),
    ("RTC: noise and divergence check", ("ModalRtc.measured_noise_var_m2", "DivergenceDetector.update")),
    ("RTC: telemetry", ("PolTelemetry.add",)),
    ("DM: command to shape", ("shape_of_command",)),
    ("messages: encode", ("WireCodec.encode",)),
    ("messages: decode", ("WireCodec.decode",)),
    ("messages: values for readers in the process (checks, array copies)", ("WireCodec.normalize",)),
    ("messages: array checks (size, finite)", ("from_float64_field",)),
    ("messages: DDS publish (recorder, other processes)", ("Publisher.publish",)),
    ("messages: DDS matched-reader count", ("Publisher.get_subscription_count",)),
    ("messages: direct delivery", ("IntraProcessBus.deliver",)),
    ("telescope node, rest", ("TelescopeNode.",)),
    ("WFS node, rest", ("WfsNode.",)),
    ("RTC node, rest", ("RtcNode.",)),
    ("DM node, rest", ("DmNode.",)),
    ("node bookkeeping (counters, time marks, status)", ("LoopNode.", "FrameTimeLog.")),
    ("idle (waiting for the next action)", ("Condition.wait", "Event.wait", "spin_until_future_complete")),
)


def stage_of(frames: list[str]) -> str:
    """The innermost stage on a stack (frames root first), or ``other``."""
    for frame in reversed(frames):
        for stage, names in STAGES:
            if any(frame.startswith(name) for name in names):
                return stage
    return "other"


def functions_on(frames: list[str]) -> set[str]:
    """The functions on a stack, once each, without their line (``LoopNode.set_state (eclips_common/node.py)``)."""
    return {frame.rsplit(":", 1)[0] + ")" if frame.endswith(")") and ":" in frame else frame
            for frame in frames if not frame.startswith(("thread (", "process "))}


def parse_raw(path: Path, keys=lambda frames: (stage_of(frames),)) -> dict[str, collections.Counter]:
    """Samples per thread (``thread (tid): name``) and key of py-spy's ``--format raw`` output.

    ``keys(frames)`` gives the keys a stack's samples count for: its stage (the
    default), or every function on it (:func:`functions_on`, inclusive shares).
    """
    threads: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    for line in path.read_text().splitlines():
        stack, _, count = line.rpartition(" ")
        frames = stack.split(";")
        # py-spy names a thread "thread (tid): name" (or "process ..." first with --subprocesses).
        thread = next((f for f in frames if f.startswith("thread (")), "thread (0): ?")
        for key in keys(frames):
            threads[thread][key] += int(count)
    return threads


def thread_cpu_s(pid: int) -> dict[int, float]:
    """User + system CPU seconds of every thread of ``pid``, by thread id (``/proc/<pid>/task``)."""
    tick_s = 1.0 / os.sysconf("SC_CLK_TCK")
    cpu = {}
    for stat in Path(f"/proc/{pid}/task").glob("*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        cpu[int(stat.parent.name)] = (int(fields[11]) + int(fields[12])) * tick_s
    return cpu


def loop_process_pid(parent_pid: int, marker: str, timeout_s: float) -> int:
    """The pid of the descendant of ``parent_pid`` whose command line contains ``marker``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        children = {}
        for stat in Path("/proc").glob("[0-9]*/stat"):
            try:
                ppid = int(stat.read_text().rsplit(")", 1)[1].split()[1])
                cmdline = (stat.parent / "cmdline").read_bytes().replace(b"\0", b" ").decode()
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append((int(stat.parent.name), cmdline))
        todo = [parent_pid]
        while todo:
            for pid, cmdline in children.get(todo.pop(), []):
                if marker in cmdline:
                    return pid
                todo.append(pid)
        time.sleep(0.2)
    raise RuntimeError(f"no process with {marker!r} under pid {parent_pid} after {timeout_s:g} s")


def commands_received(bag: Path, start_ns: int, stop_ns: int) -> int:
    """Commands (one a frame) the recorder received between ``start_ns`` and ``stop_ns`` (wall clock)."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    from eclips_common.qos import TOPIC_COMMAND
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        connections = [c for c in reader.connections if c.topic == TOPIC_COMMAND]
        return sum(1 for _, bag_ns, _ in reader.messages(connections=connections) if start_ns <= bag_ns <= stop_ns)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--timing", choices=("realtime", "lockstep"), default="realtime")
    parser.add_argument("--rate-hz", type=float, default=1000.0)
    parser.add_argument("--grid-size-px", type=int, default=64)
    parser.add_argument("--pixels-across", type=int, default=64)
    parser.add_argument("--magnitude-v", type=float, default=0.0)
    parser.add_argument("--deployment", default="composed", help="profiled: the process of the WFS node")
    parser.add_argument("--warmup-s", type=float, default=8.0, help="loop time before sampling starts")
    parser.add_argument("--profile-s", type=float, default=12.0)
    parser.add_argument("--sample-rate-hz", type=int, default=250)
    parser.add_argument("--output", type=Path, default=Path("runs/profile_frame.json"))
    parser.add_argument("--functions", type=int, default=0,
                        help="also print the N functions with the most samples on their stack, per thread")
    parser.add_argument("--record", action=argparse.BooleanOptionalAction, default=True,
                        help="run the recorder beside the loop (what it costs the loop's process: run both)")
    args = parser.parse_args(argv)
    if args.timing == "lockstep" and not args.record:
        parser.error("--no-record needs --timing realtime: a lockstep profile counts its frames in the bag")
    py_spy = shutil.which("py-spy")
    if py_spy is None:
        parser.error("py-spy not found: install it with `./eclips exec pip install py-spy`")
    # A lockstep run goes as fast as it can: long enough for any speed, stopped once profiled.
    duration_s = args.warmup_s + args.profile_s + 5.0 if args.timing == "realtime" else 3600.0
    with tempfile.TemporaryDirectory(prefix="profile_frame_") as tmp:
        run_dir = Path(tmp) / "run"
        command = [sys.executable, "-m", "eclips_bringup.loop", "--timing", args.timing,
                   "--deployment", args.deployment, "--rate-hz", str(args.rate_hz),
                   "--grid-size-px", str(args.grid_size_px), "--pixels-across", str(args.pixels_across),
                   "--magnitude-v", str(args.magnitude_v), "--duration-s", str(duration_s),
                   "--run-dir", str(run_dir), "--record" if args.record else "--no-record"]
        loop = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            # The WFS's process: the whole loop when composed.
            pid = loop_process_pid(loop.pid, "wfs", timeout_s=120.0)
            started_s = time.monotonic()
            while time.monotonic() - started_s < args.warmup_s:
                if loop.poll() is not None:
                    raise RuntimeError(f"the loop ended before the profile: {loop.stdout.read()[-2000:]}")
                time.sleep(0.2)
            raw = Path(tmp) / "profile.txt"
            cpu_before_s = thread_cpu_s(pid)
            window_ns = [time.time_ns()]
            spy = subprocess.run([py_spy, "record", "--pid", str(pid), "--duration", str(round(args.profile_s)),
                                  "--rate", str(args.sample_rate_hz), "--nonblocking", "--threads",
                                  "--format", "raw", "--output", str(raw)], capture_output=True, text=True)
            cpu_after_s = thread_cpu_s(pid)
            window_ns.append(time.time_ns())
            if spy.returncode != 0 or not raw.exists():
                raise RuntimeError(f"py-spy failed ({spy.returncode}): {spy.stderr.strip()[-1000:]}")
            if args.timing == "lockstep":
                loop.send_signal(signal.SIGINT)
            output, _ = loop.communicate(timeout=duration_s + 120.0)
        except BaseException:
            loop.send_signal(signal.SIGINT)
            loop.wait(60)
            raise
        threads = parse_raw(raw)
        functions = parse_raw(raw, keys=functions_on) if args.functions else {}
        args.output.parent.mkdir(parents=True, exist_ok=True)
        raw_copy = args.output.with_suffix(".raw.txt")  # for flamegraph.pl or a second look
        shutil.copyfile(raw, raw_copy)
        frames = (args.rate_hz * round(args.profile_s) if args.timing == "realtime"
                  else commands_received(run_dir / "bag", *window_ns))
    if not frames:
        raise RuntimeError(f"no frame in the profile window: {output[-2000:]}")
    to_ms = 1e3 / args.sample_rate_hz / frames
    print(f"profile_frame: {args.deployment}, {args.timing}, {args.rate_hz:g} Hz, grid {args.grid_size_px} px, WFS "
          f"{args.pixels_across} px, M_V {args.magnitude_v:g}, recorder {'on' if args.record else 'off'}; py-spy {args.sample_rate_hz} Hz "
          f"for {round(args.profile_s)} s ({frames:.0f} frames) after {args.warmup_s:g} s")
    result = {"args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
              "frames": frames, "threads": {}, "loop_exit": loop.returncode, "loop_tail": output[-3000:]}
    for thread, stages in sorted(threads.items(), key=lambda kv: -sum(kv[1].values())):
        tid = int(thread.split("(", 1)[1].split(")", 1)[0])
        name = thread.split(": ", 1)[-1]
        samples = sum(stages.values())
        cpu_ms = (cpu_after_s.get(tid, 0.0) - cpu_before_s.get(tid, 0.0)) * 1e3 / frames
        print(f"\nthread {name}: {cpu_ms:.3f} ms of CPU a frame by the kernel's count, "
              f"{samples * to_ms:.3f} ms by the samples; split by the samples:")
        for stage, n in sorted(stages.items(), key=lambda kv: -kv[1]):
            print(f"   {stage:52s} {n / samples * cpu_ms:7.3f} ms  ({n / samples:6.1%})")
        result["threads"][name] = {"cpu_ms_per_frame": cpu_ms, "sampled_ms_per_frame": samples * to_ms,
                                   "stage_fraction": {stage: n / samples for stage, n in stages.items()}}
        if args.functions:
            print(f"   the {args.functions} functions with the most samples on their stack (inclusive):")
            for function, n in functions[thread].most_common(args.functions):
                print(f"      {n / samples:6.1%}  {function}")
    others_ms = sum(cpu_after_s.get(tid, 0.0) - cpu_before_s.get(tid, 0.0) for tid in cpu_after_s
                    if not any(f"({tid})" in thread for thread in threads)) * 1e3 / frames
    print(f"\nthe process's other threads (DDS, not Python): {others_ms:.3f} ms of CPU a frame")
    result["other_threads_cpu_ms_per_frame"] = others_ms
    args.output.write_text(json.dumps(result, indent=1))
    print(f"\nloop exit status {loop.returncode}; wrote {args.output} and the samples, {raw_copy}")
    print("\n".join(line for line in output.splitlines() if line.startswith(("node ", "dm ", "rtc ", "wfs ",
                                                                              "telescope ", "recorder "))))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
