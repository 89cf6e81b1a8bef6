"""Raw transport baseline of the loop: a bare rclpy ping-pong between two processes.

``bench_loop.py`` runs it beside every loop configuration; by hand::

    ./eclips exec python benchmarks/transport_baseline.py run --rate-hz 1000 \\
        --payloads 16384,4096,10 --duration-s 5

Process *ping* publishes, at ``rate_hz`` from a timer (never a busy wait: two
cores), OpdFrame messages whose ``float64[]`` field holds n doubles, filled
through bytes as the nodes do (``eclips_common.msgconv``); process *pong*
answers each at once on a reply topic. Both spin rclpy's EventsExecutor
(``eclips_common.node.make_executor``) and use the loop's QoS (``LOOP_QOS``),
on the caller's isolated ROS domain. The payload sizes run one after the
other, ``duration_s`` each (after ``warmup_s`` of unmeasured messages), so that
a small message never waits behind a large one in the other's queue.

Times are marked as the loop nodes mark theirs (``FrameTimeLog``): the sender
after ``publish`` returns, the receiver on entering its callback; one way is
the difference, both on this machine's wall clock.
"""
from __future__ import annotations

import argparse
import ctypes
import json
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import loop_stats

_PR_SET_PDEATHSIG = 1
# After the last message of a size, time for its answers to come back before the next size.
DRAIN_S = 0.3
MATCH_TIMEOUT_S = 60.0


def ping_topic(n: int) -> str:
    return f"/bench/ping_{n}"


def pong_topic(n: int) -> str:
    return f"/bench/pong_{n}"


def _spin(node, executor, done) -> None:
    """Spin one event at a time until SIGINT/SIGTERM or ``done()`` (as eclips_common.node.run_node)."""
    import rclpy
    stop_requested = []
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop_requested.append(True))
    executor.add_node(node)
    try:
        while not stop_requested and not done() and rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
    finally:
        node.times.save()
        executor.remove_node(node)
        node.destroy_node()
        rclpy.try_shutdown()


def run_ping(rate_hz: float, payloads: list[int], duration_s: float, warmup_s: float, log_path: str,
             priority: int = 0) -> int:
    """Publish each payload size in turn at ``rate_hz``; log publish and answer times."""
    import rclpy
    from rclpy.node import Node
    from rclpy.signals import SignalHandlerOptions

    from eclips_common.msgconv import to_float64_field
    from eclips_common.node import make_executor
    from eclips_common.qos import LOOP_QOS
    from eclips_common.realtime import set_process_priority
    from eclips_common.timing_log import FrameTimeLog
    from eclips_msgs.msg import OpdFrame

    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = Node("bench_ping")
    node.times = FrameTimeLog(log_path)
    pubs = {n: node.create_publisher(OpdFrame, ping_topic(n), LOOP_QOS) for n in payloads}
    subs = [node.create_subscription(
        OpdFrame, pong_topic(n), lambda msg, n=n: node.times.mark(f"pong_{n}_received", msg.frame_index, time.time()),
        LOOP_QOS) for n in payloads]
    rng = np.random.default_rng(0)
    values = {n: rng.normal(size=n) for n in payloads}
    ticks_per_size = int(round((warmup_s + duration_s) * rate_hz))
    drain_ticks = int(np.ceil(DRAIN_S * rate_hz))
    state = {"size": -1, "tick": 0, "failed": ""}
    started_s = time.monotonic()

    def tick() -> None:
        if state["size"] < 0:
            if all(p.get_subscription_count() for p in pubs.values()) and all(
                    s.get_publisher_count() for s in subs):
                state["size"] = 0
            elif time.monotonic() - started_s > MATCH_TIMEOUT_S:
                state["failed"] = "pong never matched"
            return
        n, k = payloads[state["size"]], state["tick"]
        state["tick"] += 1
        if k < ticks_per_size:
            msg = OpdFrame(frame_index=k, grid_size_px=n)
            msg.opd_m = to_float64_field(values[n])
            pubs[n].publish(msg)
            node.times.mark(f"ping_{n}_published", k, time.time())
        elif k >= ticks_per_size + drain_ticks:
            state["size"], state["tick"] = state["size"] + 1, 0

    node.create_timer(1.0 / rate_hz, tick)
    set_process_priority(priority)
    _spin(node, make_executor(), lambda: state["size"] >= len(payloads) or bool(state["failed"]))
    if state["failed"]:
        print(f"transport_baseline ping: {state['failed']}", file=sys.stderr)
        return 1
    return 0


def run_pong(payloads: list[int], log_path: str, priority: int = 0) -> int:
    """Answer every ping at once with the message received; log arrival times."""
    import rclpy
    from rclpy.node import Node
    from rclpy.signals import SignalHandlerOptions

    from eclips_common.node import make_executor
    from eclips_common.qos import LOOP_QOS
    from eclips_common.realtime import set_process_priority
    from eclips_common.timing_log import FrameTimeLog
    from eclips_msgs.msg import OpdFrame

    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = Node("bench_pong")
    node.times = FrameTimeLog(log_path)
    for n in payloads:
        pub = node.create_publisher(OpdFrame, pong_topic(n), LOOP_QOS)

        def answer(msg, n=n, pub=pub):
            node.times.mark(f"ping_{n}_received", msg.frame_index, time.time())
            pub.publish(msg)

        node.create_subscription(OpdFrame, ping_topic(n), answer, LOOP_QOS)
    set_process_priority(priority)
    _spin(node, make_executor(), lambda: False)
    return 0


def _die_with_parent() -> None:
    # As the loop supervisor does: no ping or pong outlives a killed benchmark.
    ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


def measure(rate_hz: float, payloads, duration_s: float, warmup_s: float, env: dict, work_dir: Path,
            priorities: tuple[int, int] = (0, 0)) -> dict:
    """Run pong and ping as two processes on ``env``'s ROS domain; return the statistics per size.

    Parameters
    ----------
    rate_hz : float
        Publishing rate of the ping.
    payloads : iterable of int
        Payload sizes in doubles, measured one after the other.
    duration_s, warmup_s : float
        Measured time per size, and unmeasured time before it.
    env : dict
        Environment of the two processes (``eclips_common.isolation.isolated_environment``).
    work_dir : Path
        Where the two time logs are written.
    priorities : (int, int)
        SCHED_FIFO priorities of ping and pong (0: the normal scheduler), to
        compare with a loop run under the same (`eclips_common.realtime`).

    Returns
    -------
    dict
        ``{"payloads": loop_stats.baseline_statistics(...), "exit": {...}}``.

    Raises
    ------
    RuntimeError
        If the ping fails or does not finish in time.
    """
    payloads = sorted({int(n) for n in payloads}, reverse=True)
    work_dir.mkdir(parents=True, exist_ok=True)
    ping_log, pong_log = work_dir / "ping.npz", work_dir / "pong.npz"
    for path in (ping_log, pong_log):
        path.unlink(missing_ok=True)
    sizes = ",".join(map(str, payloads))
    script = str(Path(__file__).resolve())
    pong = subprocess.Popen([sys.executable, script, "pong", "--payloads", sizes, "--log", str(pong_log),
                             "--priority", str(priorities[1])],
                            env=env, start_new_session=True, preexec_fn=_die_with_parent)
    try:
        ping = subprocess.Popen([sys.executable, script, "ping", "--payloads", sizes, "--log", str(ping_log),
                                 "--rate-hz", repr(rate_hz), "--duration-s", repr(duration_s),
                                 "--warmup-s", repr(warmup_s), "--priority", str(priorities[0])],
                                env=env, start_new_session=True, preexec_fn=_die_with_parent)
        timeout_s = MATCH_TIMEOUT_S + 30.0 + len(payloads) * (warmup_s + duration_s + DRAIN_S) * 2.0
        try:
            ping_exit = ping.wait(timeout_s)
        except subprocess.TimeoutExpired:
            ping.kill()
            ping.wait()
            raise RuntimeError(f"transport baseline: ping did not finish in {timeout_s:.0f} s") from None
    finally:
        pong.send_signal(signal.SIGINT)
        try:
            pong.wait(10)
        except subprocess.TimeoutExpired:
            pong.kill()
            pong.wait()
    if ping_exit != 0 or not ping_log.is_file() or not pong_log.is_file():
        raise RuntimeError(f"transport baseline failed (ping exit {ping_exit}, pong exit {pong.returncode})")
    from eclips_common.timing_log import load_time_log
    stats = loop_stats.baseline_statistics(load_time_log(ping_log), load_time_log(pong_log), payloads, warmup_s)
    return {"rate_hz": rate_hz, "duration_s": duration_s, "warmup_s": warmup_s, "payloads": stats,
            "exit": {"ping": ping_exit, "pong": pong.returncode}}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="role", required=True)
    for role in ("run", "ping", "pong"):
        p = sub.add_parser(role)
        p.add_argument("--payloads", required=True, help="payload sizes in doubles, comma separated")
        if role != "pong":
            p.add_argument("--rate-hz", type=float, default=1000.0)
            p.add_argument("--duration-s", type=float, default=5.0, help="measured time per payload size")
            p.add_argument("--warmup-s", type=float, default=0.5, help="unmeasured time before each size")
        if role != "run":
            p.add_argument("--log", required=True, help="time log to write (npz)")
        p.add_argument("--priority", type=int, default=0,
                       help="SCHED_FIFO priority of ping and pong (0: the normal scheduler)")
    args = parser.parse_args(argv)
    payloads = [int(n) for n in args.payloads.split(",")]
    if args.role == "ping":
        return run_ping(args.rate_hz, payloads, args.duration_s, args.warmup_s, args.log, args.priority)
    if args.role == "pong":
        return run_pong(payloads, args.log, args.priority)
    from eclips_common.isolation import allocate_domain_id, isolated_environment
    with tempfile.TemporaryDirectory(prefix="transport_baseline_") as tmp:
        result = measure(args.rate_hz, payloads, args.duration_s, args.warmup_s,
                         isolated_environment(allocate_domain_id()), Path(tmp), (args.priority, args.priority))
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
