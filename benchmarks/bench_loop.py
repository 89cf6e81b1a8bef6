"""Latency of the real-time loop, per hop and end to end, beside a raw transport baseline.

Run (all of it takes some 40 minutes; see docs/performance.md)::

    ./eclips exec python benchmarks/bench_loop.py
    ./eclips exec python benchmarks/bench_loop.py --quick --configs 32 --rates 100   # smoke run

For every configuration (WFS sampling x loop rate) the whole loop (telescope,
WFS, RTC, DM, in the processes of ``--deployment``, with the recorder unless
``--no-record``, as ``eclips_bringup.loop`` starts them) runs in real time with
``time_log_dir`` set, so that every node keeps the wall-clock time of each
frame's events and writes them when it stops. From those logs (``loop_stats``):
the latency of every hop and end to end (p50 / p99 / p99.9 / max), the jitter of
the frame period, lost and late frames; from the nodes' status: the messages
each hop never delivered; from ``/proc``: the CPU of every process over the
steady state. Just before each loop run, a bare rclpy ping-pong
(``transport_baseline``) measures the raw transport of the same payload sizes
at the same rate with the same QoS, in the form the deployment uses (raw bytes;
two nodes of one process for ``composed``, two processes otherwise); every
transport hop is printed as a ratio to it. With ``--hosts netns`` each process of
the deployment runs on a host of its own, a network namespace
(``eclips_bringup.hosts``; the recorder stays on this machine's own network), DDS
over UDP between them, and the ping-pong runs between the WFS's host and the
RTC's, across the same veth link. Optionally, per WFS sampling, a
search finds the highest rate the loop holds for ``--max-duration-s`` with no
lost frame; that rate's run is reported as one more configuration.

Everything goes to a JSON file (``--output``), rewritten after each run.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import signal
import statistics
import sys
import time
from contextlib import ExitStack
from datetime import datetime, timezone
from pathlib import Path


import loop_stats
import transport_baseline

#: The deployment the README recommends for real time (docs/performance.md says why).
RECOMMENDED_DEPLOYMENT = "composed"
# CPU sampling period: fine enough for a 1 s steady window, negligible load.
CPU_SAMPLE_S = 0.25
# Time a node gets to stop (and write its time log) after SIGINT before it is killed.
STOP_TIMEOUT_S = 30.0
_CLOCK_TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")


def process_cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of a process, None once it has gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) * _CLOCK_TICK_S


def machine_cpu_s() -> tuple[float, float]:
    """CPU seconds of the whole machine (all cores): busy (user, nice, system, irq, softirq) and steal.

    The machine is shared: its busy time minus the loop's shows how loaded it
    was by others; steal is time the hypervisor gave to other machines.
    """
    user, nice, system, _idle, _iowait, irq, softirq, steal = (
        int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:9])
    return (user + nice + system + irq + softirq) * _CLOCK_TICK_S, steal * _CLOCK_TICK_S


class CpuSampler:
    """Cumulative CPU seconds of named processes and of the machine, sampled on request."""

    def __init__(self, pids: dict):
        self.pids = dict(pids)
        self.times_s: list[float] = []
        self.cpu_s = {name: [] for name in (*self.pids, "machine_busy", "machine_steal")}

    def sample(self) -> None:
        values = {name: process_cpu_s(pid) for name, pid in self.pids.items()}
        values["machine_busy"], values["machine_steal"] = machine_cpu_s()
        self.times_s.append(time.time())
        for name, value in values.items():
            series = self.cpu_s[name]
            # A process that has exited keeps its last reading (it uses no more CPU).
            series.append(value if value is not None else (series[-1] if series else 0.0))

    def shares(self, start_s: float, end_s: float) -> dict:
        return loop_stats.cpu_shares(self.times_s, self.cpu_s, start_s, end_s)


def run_loop_once(args, pixels_across: int, rate_hz: float, duration_s: float, run_dir: Path,
                  domain_id: int, stop_on_loss: bool = False) -> dict:
    """Prepare and run the loop in real time once; return its statistics, CPU and node counters.

    With ``stop_on_loss`` the run stops as soon as a node reports a lost frame
    (a try of the rate search has failed then: the rest would only cost time).
    """
    from eclips_bringup.hosts import placed
    from eclips_bringup.loop import deployment_of, placement_of
    from eclips_bringup.monitor import StatusMonitor
    from eclips_bringup.nodes import RECORDER
    from eclips_bringup.prepare import RunSpec, prepare_run
    from eclips_bringup.supervisor import Supervisor
    from eclips_common.isolation import isolated_environment
    from eclips_common.timing_log import load_time_log

    log_dir = run_dir / "timing"
    # The benchmark's own run folders: each try starts from an empty one.
    shutil.rmtree(run_dir, ignore_errors=True)
    spec = RunSpec(rate_hz=float(rate_hz), pixels_across=pixels_across, grid_size_px=args.grid_size_px,
                   num_modes=args.num_modes, delay_frames=args.delay_frames, duration_s=duration_s,
                   timing="realtime", record=args.record, record_decimation=args.record_decimation,
                   time_log_dir=str(log_dir.resolve()),
                   realtime_priority=args.realtime_priority, deployment=args.deployment,
                   hosts=";".join(host_entries(args)), host_backend=args.hosts)
    params_file = prepare_run(spec, run_dir, args.bags_dir, args.cache_dir)
    specs = deployment_of(str(params_file))
    hosts = ExitStack()
    placement = hosts.enter_context(placed(*placement_of(str(params_file), specs), domain_id))
    # A node killed at stop writes no time log: on a loaded machine 5 s was seen not to suffice.
    supervisor = Supervisor(specs, str(params_file), {**isolated_environment(domain_id), **placement.environment},
                            stop_timeout_s=STOP_TIMEOUT_S, launch_prefixes=placement.launch_prefixes)
    started_s = time.monotonic()
    outcome = "finished"
    monitor = None
    try:
        # finished() follows the frame the DM last answered, not its command count:
        # safe-state commands answer a frame again.
        monitor = StatusMonitor(domain_id)
        supervisor.start()
        sampler = CpuSampler({**{name: p.pid for name, p in supervisor.processes.items()},
                              "harness": os.getpid()})
        deadline_s = started_s + args.startup_timeout_s + 2.0 * duration_s
        while not monitor.finished():
            if supervisor.failed():
                outcome = f"node(s) exited during the run: {supervisor.failed()}"
                break
            if time.monotonic() > deadline_s:
                outcome = f"not finished after {deadline_s - started_s:.0f} s"
                break
            if stop_on_loss and any(status.frames_lost for status in monitor.latest.values()):
                outcome = "stopped early: a node counted lost frames"
                break
            sampler.sample()
            time.sleep(CPU_SAMPLE_S)
        # The DM applies the last command delay_frames after its exposure end.
        time.sleep(2.0 * args.delay_frames / rate_hz + 0.1)
    finally:
        exits = supervisor.stop()
        # The nodes publish their final counters as they stop.
        time.sleep(0.3)
        if monitor is not None:
            monitor.close()
        hosts.close()
    wall_s = time.monotonic() - started_s
    nodes = {name: {"state": s.state, "processed": s.frames_processed, "rejected": s.frames_rejected,
                    "late": s.frames_late, "lost": s.frames_lost,
                    "mean_ms": s.processing_time_mean_s * 1e3, "max_ms": s.processing_time_max_s * 1e3,
                    "inputs_lost": dict(zip(s.input_topics, (int(v) for v in s.inputs_lost))),
                    "warnings_repeated": s.warnings_repeated}
             for name, s in sorted(monitor.latest.items())}
    missing = [name for name in loop_stats.LOOP_NODE_NAMES if not (log_dir / f"{name}.npz").is_file()]
    clean = all(code in (0, -signal.SIGINT) for code in exits.values())
    # An opened loop still answers every frame (flat safe-state commands, applied on time): no
    # frame is lost, and only the RTC's status while open says it no longer corrects anything.
    opened = None if monitor is None or monitor.opened is None else monitor.opened.message
    result = {"outcome": outcome, "exit": exits, "wall_s": wall_s, "nodes": nodes, "run_dir": str(run_dir),
              "completed": outcome == "finished" and clean and not missing, "stats": None, "cpu": None,
              "opened": opened}
    if missing:
        result["outcome"] += f"; no time log from {missing}"
        return result
    logs = {name: load_time_log(log_dir / f"{name}.npz") for name in loop_stats.LOOP_NODE_NAMES}
    stats = loop_stats.loop_statistics(logs, float(rate_hz), args.delay_frames, args.warmup_s)
    result["stats"] = stats
    window = stats["window"]
    if window["start_s"] is not None:
        result["cpu"] = sampler.shares(window["start_s"], window["end_s"])
        result["cpu"]["processes"] = [name for name in supervisor.processes if name != RECORDER.name]
        result["cpu"]["loop_total"] = sum(result["cpu"][name] or 0.0 for name in result["cpu"]["processes"])
    return result


def payload_sizes(args, pixels_across: int) -> dict:
    """Doubles carried by each transport hop: OPD grid^2, image px^2 (and two truth vectors), the command
    (with the frame's estimate and truth: 4 vectors of num_modes), the DM state (num_modes)."""
    grid, modes = args.grid_size_px, args.num_modes
    return {"opd": grid * grid, "image": pixels_across * pixels_across + 2 * modes, "command": 4 * modes,
            "surface": modes}


def attach_baseline(point: dict, baseline: dict, sizes: dict) -> None:
    """Ratios of every transport hop to the baseline of its payload size, and of the
    end-to-end ready latency to the sum of its three transport baselines."""
    point["baseline"] = baseline
    if point["stats"] is None:
        return
    one_way = {kind: baseline["payloads"][n]["one_way"] for kind, n in sizes.items()}
    hops = point["stats"]["hops"]
    ratios = {hop.key: loop_stats.ratios_to_baseline(hops[hop.key], one_way[hop.payload])
              for hop in loop_stats.LOOP_HOPS if hop.payload}
    floor = loop_stats.summed_baseline([one_way["opd"], one_way["image"], one_way["command"]])
    ratios["end_to_end_ready"] = loop_stats.ratios_to_baseline(hops["end_to_end_ready"], floor)
    point["ratios"] = ratios


def point_dir(args, pixels_across: int, rate_hz: float, search_try: bool = False) -> Path:
    """Run folder of one configuration; the tries of the rate search have their own."""
    return args.work_dir / f"{pixels_across}px_{rate_hz:g}hz{'_search' if search_try else ''}"


def host_entries(args) -> list[str]:
    """Where ``--hosts netns`` puts the processes: ``--placement``, or each process of the
    deployment on a host of its own (named after its nodes); nothing for ``--hosts local``."""
    if args.hosts == "local":
        return []
    from eclips_bringup.hosts import split_hosts
    if args.placement:
        return split_hosts(args.placement)
    from eclips_bringup.nodes import deployment_specs
    from eclips_bringup.prepare import RunSpec
    specs = deployment_specs(*RunSpec(deployment=args.deployment).deployment_groups())
    return [f"{spec.name.replace('+', '_')[:16]}={','.join(spec.nodes)}" for spec in specs]


def baseline_priorities(base: int) -> tuple[int, int]:
    """SCHED_FIFO priorities of ping and pong: the telescope's and the DM's in the loop."""
    from eclips_common.realtime import loop_priorities
    priorities = loop_priorities(base)
    return priorities["telescope"], priorities["dm"]


def measure_baseline(args, pixels_across: int, rate_hz: float, domains: dict, run_dir: Path) -> dict | None:
    """The transport baseline of one configuration's payload sizes; None (and why, printed) if it failed.

    A failed baseline costs the ratios of one configuration, not the rest of a long run.
    """
    from eclips_bringup.hosts import parse_hosts, placed
    from eclips_bringup.nodes import NODES_BY_NAME
    from eclips_common.isolation import isolated_environment
    # Ping where the WFS runs, pong where the RTC does: the image's link.
    node_hosts = parse_hosts(host_entries(args), set(NODES_BY_NAME))
    ping_pong = {"ping": node_hosts["wfs"], "pong": node_hosts["rtc"]}
    try:
        with placed(args.hosts, ping_pong, domains["baseline"]) as placement:
            return transport_baseline.measure(
                rate_hz, payload_sizes(args, pixels_across).values(), args.baseline_duration_s, args.warmup_s,
                {**isolated_environment(domains["baseline"]), **placement.environment},
                run_dir.with_name(run_dir.name + "_baseline"), baseline_priorities(args.realtime_priority),
                raw=True, intra_process=args.deployment == "composed" and args.hosts == "local",
                launch_prefixes=(placement.launch_prefixes.get("ping", ()), placement.launch_prefixes.get("pong", ())))
    except RuntimeError as exc:
        print(f"   {exc}: no ratios for this configuration", flush=True)
        return None


def run_point(args, pixels_across: int, rate_hz: float, duration_s: float, domains: dict,
              search_try: bool = False) -> dict:
    """One configuration: the transport baseline, then the loop; a try of the rate
    search has no baseline and stops at its first lost frame."""
    sizes = payload_sizes(args, pixels_across)
    run_dir = point_dir(args, pixels_across, rate_hz, search_try)
    baseline = None if search_try else measure_baseline(args, pixels_across, rate_hz, domains, run_dir)
    point = run_loop_once(args, pixels_across, rate_hz, duration_s, run_dir, domains["loop"],
                          stop_on_loss=search_try)
    point["config"] = {"pixels_across": pixels_across, "grid_size_px": args.grid_size_px,
                       "num_modes": args.num_modes, "rate_hz": float(rate_hz), "delay_frames": args.delay_frames,
                       "duration_s": duration_s, "payload_doubles": sizes,
                       "realtime_priority": args.realtime_priority, "deployment": args.deployment,
                       "record": args.record, "hosts": args.hosts, "placement": host_entries(args)}
    point["baseline"], point["ratios"] = None, {}
    if baseline is not None:
        attach_baseline(point, baseline, sizes)
    node_lost = sum(n["lost"] for n in point["nodes"].values())
    point["sustained"] = (loop_stats.sustained(point["stats"], node_lost, point["completed"], args.rate_tolerance,
                                               point["opened"])
                          if point["stats"] else (False, point["outcome"]))
    return point


def _ms(value) -> str:
    return f"{value:10.3f}" if value is not None else f"{'-':>10}"


def _ratio(ratios: dict | None) -> str:
    if not ratios:
        return ""
    return "/".join(f"{ratios[k]:.1f}" if ratios[k] is not None else "-" for k in ("p50", "p99", "p999", "max"))


def format_point(point: dict, title: str) -> str:
    """The readable report of one configuration."""
    c, stats = point["config"], point["stats"]
    lines = [f"== {title}: WFS {c['pixels_across']} px, grid {c['grid_size_px']} px, {c['num_modes']} modes, "
             f"{c['rate_hz']:g} Hz, delay {c['delay_frames']:g} frames, {c['duration_s']:g} s, deployment "
             f"{c['deployment']}, recorder {'on' if c['record'] else 'off'} "
             f"(wall {point['wall_s']:.0f} s): {point['outcome']}"]
    if stats is None:
        return "\n".join(lines)
    frames, jitter = stats["frames"], stats["jitter"]
    lines.append(f"   {frames['published']} frames, {stats['window']['frames']} in the steady window "
                 f"(from {stats['warmup_s']:g} s after the first exposure end)")
    lines.append(f"   {'hop':<44}{'p50 ms':>10}{'p99 ms':>10}{'p99.9 ms':>10}{'max ms':>10}"
                 f"   x baseline p50/p99/p99.9/max")
    sizes = c["payload_doubles"]
    for hop in loop_stats.LOOP_HOPS:
        s = stats["hops"][hop.key]
        note = ""
        if hop.payload:
            note = f"  ({sizes[hop.payload]} doubles)"
        elif hop.key == "end_to_end_ready":
            note = "  (x sum of the 3 transport baselines)"
        lines.append(f"   {hop.label:<44}{_ms(s['p50_ms'])}{_ms(s['p99_ms'])}{_ms(s['p999_ms'])}{_ms(s['max_ms'])}"
                     f"   {_ratio(point['ratios'].get(hop.key))}{note if point['ratios'] else ''}")
    ready = stats["end_to_end_ready_frames"]
    if ready["p99"] is not None:
        lines.append(f"   command at DM, in frames: p50 {ready['p50']:.2f}, p99 {ready['p99']:.2f}, "
                     f"max {ready['max']:.2f} (target p99 < 1 frame: "
                     f"{'met' if stats['p99_under_one_frame'] else 'NOT met'}; on time below "
                     f"{c['delay_frames']:g}; {frames['not_ready_in_time']} frames were not)")
    if point["baseline"]:
        parts = []
        for n, b in sorted(point["baseline"]["payloads"].items(), key=lambda kv: -int(kv[0])):
            o = b["one_way"]
            parts.append(f"{n} doubles {o['p50_ms']:.3f}/{o['p99_ms']:.3f}/{o['p999_ms']:.3f}/{o['max_ms']:.3f}"
                         + (f" ({b['lost']} lost)" if b["lost"] else ""))
        form = "one process" if point["baseline"].get("intra_process") else "two processes"
        lines.append(f"   baseline one way p50/p99/p99.9/max ms (raw ping-pong, {form}, {c['rate_hz']:g} Hz): "
                     + "; ".join(parts))
    if jitter["std_ms"] is not None:
        lines.append(f"   frame period: mean {jitter['mean_period_ms']:.4f} ms (nominal {jitter['nominal_period_ms']:.4f}, "
                     f"achieved {jitter['achieved_rate_hz']:.1f} Hz), std {jitter['std_ms']:.3f} ms, "
                     f"p99 |dev| {jitter['p99_abs_deviation_ms']:.3f} ms, max |dev| "
                     f"{jitter['max_abs_deviation_ms']:.3f} ms, {jitter['ticks_late']} ticks > 0.5 frame late")
    missing = frames["missing_at"]
    lines.append(f"   frames: {frames['lost']} lost, {frames['unanswered_at_stop']} unanswered at stop, "
                 f"{frames['late']} late ({100 * frames['late_fraction']:.2f} %, applied > 0.5 frame after due); "
                 f"never reached wfs/rtc/dm: {missing['wfs']}/{missing['rtc']}/{missing['dm']}")
    episodes = stats["loss_episodes"]
    if episodes["episodes"]:
        worst = [value for value in episodes["publish_lateness_max_ms"] if value is not None]
        line = f"   lost frames in {episodes['episodes']} episodes (most in one: {max(episodes['lost'])})"
        if worst:
            line += (f"; in each the telescope published a frame up to {min(worst):.1f}-{max(worst):.1f} ms "
                     f"(median {statistics.median(worst):.1f}) after its exposure end")
        lines.append(line)
    startup = stats["startup"]
    if startup["max_ms"] is not None:
        lines.append(f"   start-up: frames 0-{len(startup['ages_ms']) - 1} reached the RTC at most "
                     f"{startup['max_ms']:.2f} ms ({startup['max_ms'] * c['rate_hz'] / 1e3:.2f} frames) after their "
                     f"exposure end")
    gc_stats = stats["gc"]
    lines.append(f"   garbage collections in the loop's processes: {gc_stats['collections']}" + (
        f", longest {gc_stats['longest_ms']:.2f} ms, {gc_stats['over_1ms']} over 1 ms" if gc_stats["collections"] else
        " (the start-up objects are frozen, and a frame frees what it allocates)"))

    def longest(stretch):
        return f"longest {stretch['longest_ms']:.2f} ms" if stretch["longest_ms"] is not None else "none"

    for name, thread in stats["realtime_threads"].items():
        off, lock, late = thread["off_cpu"], thread["lock_wait"], thread["late_start"]
        lines.append(
            f"   real-time thread of {name}'s process, steady window: in actions {100 * thread['busy_fraction']:.1f} % "
            f"of the time, on a CPU {100 * thread['cpu_fraction']:.1f} % ({thread['cpu_per_frame_ms']:.3f} ms a frame; "
            f"{thread['actions_over_one_period_cpu']} actions used more than a period); off a CPU inside actions "
            f"{off['total_s']:.3f} s ({off['over_stall']} stretches > {thread['stall_ms']:g} ms, {off['over_stall_s']:.3f} s, "
            f"{longest(off)}); waiting for the process's lock {lock['total_s']:.3f} s ({longest(lock)}); started after "
            f"due and free {late['total_s']:.3f} s ({late['over_stall']} times > {thread['stall_ms']:g} ms, {longest(late)})")
    lines.append("   node counters (processed/late/lost/rejected): " + ", ".join(
        f"{name} {n['processed']}/{n['late']}/{n['lost']}/{n['rejected']}" for name, n in point["nodes"].items()))
    lines.append("   messages that never arrived, per hop (node <- topic): " + (", ".join(
        f"{name} <- {topic} {count}" for name, n in point["nodes"].items()
        for topic, count in n.get("inputs_lost", {}).items()) or "none counted") + "; repeated warnings "
        + ", ".join(f"{name} {n['warnings_repeated']}" for name, n in point["nodes"].items() if n.get("warnings_repeated")))
    cpu = point["cpu"]
    if cpu and cpu["window_s"]:
        processes = ", ".join(f"{name} {100 * (cpu[name] or 0.0):.1f}" for name in cpu["processes"])
        recorder = f"; recorder {100 * cpu['recorder']:.1f}" if cpu.get("recorder") is not None else ""
        others = loop_stats.others_share(cpu)
        others_text = (f"others {100 * others:.0f}" if others is not None else
                       "others unknown: /proc/stat counted less than the processes ran")
        lines.append(f"   CPU % of one core over {cpu['window_s']:.1f} s, per process: {processes}; loop total "
                     f"{100 * cpu['loop_total']:.1f}{recorder}; harness {100 * cpu['harness']:.1f}; machine busy "
                     f"{100 * cpu['machine_busy']:.0f} of {100 * os.cpu_count()} ({others_text}), "
                     f"steal {100 * cpu['machine_steal']:.0f}")
    ok, reason = point["sustained"]
    lines.append(f"   sustained (no lost frame, rate held): {'yes' if ok else 'no: ' + reason}")
    return "\n".join(lines)


def format_summary(points: list, max_rates: dict) -> str:
    lines = ["== summary: end to end exposure end -> command at DM (ms), frames, CPU of the loop's processes "
             "(% of one core)",
             f"   {'WFS px':>6}{'rate Hz':>9}{'p50':>10}{'p99':>10}{'p99.9':>10}{'max':>10}{'p99 fr':>8}"
             f"{'lost':>6}{'late':>6}{'CPU %':>7}  sustained"]
    for p in points:
        c, s = p["config"], p["stats"]
        if s is None:
            lines.append(f"   {c['pixels_across']:>6}{c['rate_hz']:>9g}  {p['outcome']}")
            continue
        e = s["hops"]["end_to_end_ready"]
        cpu = p["cpu"]["loop_total"] if p["cpu"] and p["cpu"]["loop_total"] is not None else None
        lines.append(f"   {c['pixels_across']:>6}{c['rate_hz']:>9g}"
                     + "".join(f"{e[k]:10.3f}" if e[k] is not None else f"{'-':>10}"
                               for k in ("p50_ms", "p99_ms", "p999_ms", "max_ms"))
                     + (f"{s['end_to_end_ready_frames']['p99']:8.2f}" if e["p99_ms"] is not None else f"{'-':>8}")
                     + f"{s['frames']['lost']:>6}{s['frames']['late']:>6}"
                     + (f"{100 * cpu:7.1f}" if cpu is not None else f"{'-':>7}")
                     + f"  {'yes' if p['sustained'][0] else 'no'}")
    for px, m in max_rates.items():
        tries = ", ".join(f"{t['rate_hz']:g} {'ok' if t['passed'] else 'fail'}" for t in m["tries"])
        found = f"{m['max_rate_hz']:g} Hz" if m["max_rate_hz"] is not None else "none"
        lines.append(f"   max rate, WFS {px} px, {m['duration_s']:g} s with no lost frame: {found} (tries: {tries})")
    return "\n".join(lines)


def write_json(path: Path, report: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial")
    tmp.write_text(json.dumps(report, indent=1, default=float))
    os.replace(tmp, path)


def search_point(args, pixels_across: int, domains: dict, report: dict) -> None:
    """Search the highest sustained rate for one WFS sampling; report its run with a baseline."""
    tries = []

    def passes(rate_hz: float) -> bool:
        print(f"-- max-rate search, WFS {pixels_across} px: trying {rate_hz:g} Hz for {args.max_duration_s:g} s",
              flush=True)
        point = run_point(args, pixels_across, rate_hz, args.max_duration_s, domains, search_try=True)
        ok, reason = point["sustained"]
        tries.append({"rate_hz": rate_hz, "passed": ok, "reason": reason, "point": point})
        print(f"   {rate_hz:g} Hz: {'sustained' if ok else 'failed: ' + reason}", flush=True)
        return ok

    max_hz, _ = loop_stats.search_max_rate(passes, args.max_rate_start_hz, args.max_rate_min_hz,
                                           args.max_rate_limit_hz, args.max_rate_tolerance)
    result = {"max_rate_hz": max_hz, "duration_s": args.max_duration_s,
              "tries": [{k: v for k, v in t.items() if k != "point"} for t in tries], "try_points": []}
    best = None
    for t in tries:
        if t["rate_hz"] == max_hz and t["passed"]:
            best = t["point"]
        else:
            result["try_points"].append(t["point"])
    if best is not None:
        baseline = measure_baseline(args, pixels_across, max_hz, domains,
                                    point_dir(args, pixels_across, max_hz, search_try=True))
        if baseline is not None:
            attach_baseline(best, baseline, payload_sizes(args, pixels_across))
        best["max_rate_search"] = True
        report["points"].append(best)
        print(format_point(best, f"maximum rate found, WFS {pixels_across} px"), flush=True)
    report["max_rate"][str(pixels_across)] = result


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--configs", default="32,64,128", help="WFS pixels across, comma separated")
    parser.add_argument("--rates", default="100,1000", help="loop rates [Hz], comma separated")
    parser.add_argument("--grid-size-px", type=int, default=128, help="pupil grid of the OPD and DM surface")
    parser.add_argument("--num-modes", type=int, default=10)
    parser.add_argument("--deployment", default=RECOMMENDED_DEPLOYMENT,
                        help="composed, processes, or process groups such as 'telescope,wfs,dm|rtc' "
                             f"(eclips_bringup.nodes; default {RECOMMENDED_DEPLOYMENT}, the README's choice for "
                             "real time)")
    parser.add_argument("--hosts", choices=("local", "netns"), default="local",
                        help="where the processes run: this machine (local), or a network namespace each "
                             "(netns: needs root; eclips_bringup.hosts)")
    parser.add_argument("--placement", default="",
                        help="with --hosts netns: HOST=NODE,... entries separated by ';' (default: each process "
                             "of the deployment on a host of its own, the recorder on this machine)")
    parser.add_argument("--record", action=argparse.BooleanOptionalAction, default=True,
                        help="run the recorder beside the loop, as a recorded run does")
    parser.add_argument("--record-decimation", type=int, default=10,
                        help="one frame in N recorded in full (the run's record_decimation)")
    parser.add_argument("--realtime-priority", type=int, default=0,
                        help="SCHED_FIFO base priority of the nodes and of the ping-pong "
                             "(eclips_common.realtime; 0: the normal scheduler)")
    parser.add_argument("--delay-frames", type=float, default=1.5)
    parser.add_argument("--duration-s", type=float, default=20.0, help="loop run per configuration")
    parser.add_argument("--warmup-s", type=float, default=1.0,
                        help="left out of the statistics after the first frame (loop and baseline)")
    parser.add_argument("--baseline-duration-s", type=float, default=10.0, help="ping-pong per payload size")
    parser.add_argument("--max-rate-search", choices=("on", "off"), default="on")
    parser.add_argument("--max-duration-s", type=float, default=60.0, help="loop run per try of the search")
    parser.add_argument("--max-rate-start-hz", type=float, default=1000.0)
    parser.add_argument("--max-rate-min-hz", type=float, default=50.0)
    parser.add_argument("--max-rate-limit-hz", type=float, default=8000.0)
    parser.add_argument("--max-rate-tolerance", type=float, default=0.1,
                        help="bisection stops when (fail - pass) / pass is below this")
    parser.add_argument("--rate-tolerance", type=float, default=0.01,
                        help="achieved telescope rate may fall short of the nominal one by this fraction")
    parser.add_argument("--startup-timeout-s", type=float, default=120.0,
                        help="allowed for preparation and node start-up, on top of twice the duration")
    parser.add_argument("--quick", action="store_true", help="smoke run: 2 s runs and baselines, no search")
    parser.add_argument("--output", type=Path, default=Path("runs/bench_loop.json"))
    parser.add_argument("--work-dir", type=Path, default=Path("runs/bench_loop"),
                        help="run folders and time logs of every configuration")
    parser.add_argument("--bags-dir", type=Path, default=Path("bags"))
    parser.add_argument("--cache-dir", type=Path, default=Path("runs/cache"))
    args = parser.parse_args(argv)
    from eclips_common.params import RECORD_DECIMATION
    if not 0 <= args.record_decimation <= RECORD_DECIMATION.max_value:
        parser.error(f"--record-decimation must be in 0..{RECORD_DECIMATION.max_value} (0: no full frame), "
                     f"got {args.record_decimation}")
    if args.quick:
        args.duration_s = args.baseline_duration_s = 2.0
        args.max_rate_search = "off"
    args.configs = [int(v) for v in args.configs.split(",")]
    args.rates = [float(v) for v in args.rates.split(",")]
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    from eclips_common.isolation import allocate_domain_id
    domains = {"loop": allocate_domain_id(), "baseline": allocate_domain_id()}
    report = {"meta": {"started": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                       "host": platform.node(), "cpu_count": os.cpu_count(), "python": platform.python_version(),
                       "load_average_at_start": os.getloadavg(), "domains": domains,
                       "args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}},
              "points": [], "max_rate": {}}
    total = len(args.configs) * len(args.rates)
    scheduler = f"SCHED_FIFO from priority {args.realtime_priority}" if args.realtime_priority else "normal (CFS)"
    print(f"bench_loop: {total} configurations (WFS {args.configs} px x {args.rates} Hz), grid "
          f"{args.grid_size_px} px, deployment {args.deployment}, hosts {args.hosts} {host_entries(args) or ''}, "
          f"recorder {'on' if args.record else 'off'}, "
          f"{args.duration_s:g} s each, baseline {args.baseline_duration_s:g} s per size, "
          f"max-rate search {args.max_rate_search}; scheduler {scheduler}; load average {os.getloadavg()[0]:.2f} on "
          f"{os.cpu_count()} cores; writing {args.output}", flush=True)
    done = 0
    for px in args.configs:
        for rate_hz in args.rates:
            done += 1
            print(f"-- [{done}/{total}] WFS {px} px at {rate_hz:g} Hz: baseline, then the loop for "
                  f"{args.duration_s:g} s", flush=True)
            point = run_point(args, px, rate_hz, args.duration_s, domains)
            report["points"].append(point)
            write_json(args.output, report)
            print(format_point(point, f"[{done}/{total}]"), flush=True)
        if args.max_rate_search == "on":
            search_point(args, px, domains, report)
            write_json(args.output, report)
    report["meta"]["finished"] = datetime.now(timezone.utc).isoformat(timespec="seconds")
    write_json(args.output, report)
    print(format_summary(report["points"], report["max_rate"]), flush=True)
    print(f"bench_loop: wrote {args.output}", flush=True)
    return 0 if all(p["completed"] for p in report["points"]) else 1


if __name__ == "__main__":
    sys.exit(main())
