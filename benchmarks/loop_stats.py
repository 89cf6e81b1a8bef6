"""Statistics of the loop benchmark, computed from per-frame event times.

Pure functions (numpy only, no ROS): they take the time logs the nodes write
(``eclips_common.timing_log.load_time_log``: ``{event: (frame_index, time_s)}``),
keyed by node name, and return plain dicts ready for JSON. ``bench_loop.py``
runs the loop and prints them; ``tests/test_bench_loop.py`` checks them on
synthetic logs.

Counting conventions:

- latency and period statistics cover the steady state: the frames whose
  exposure ended at least ``warmup_s`` after the first one (the first frames
  pay one-time costs: first allocation of every message, cold caches);
- lost, late and not-ready frames are counted over the whole run: a frame lost
  at start-up is lost too.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

#: The loop's node names, in chain order.
LOOP_NODE_NAMES = ("telescope", "wfs", "rtc", "dm")


@dataclass(frozen=True)
class Hop:
    """One measured interval of a frame: from one node event to another.

    ``payload`` names the message a transport hop carries (``"opd"``, ``"image"``,
    ``"command"``, ``"surface"``), so that it can be compared with the raw
    transport baseline of the same size; ``None`` for hops that are not transport.
    """

    key: str
    label: str
    start: tuple[str, str]
    end: tuple[str, str]
    payload: str | None = None


#: Every hop of a frame, in the order the frame goes through them.
LOOP_HOPS = (
    Hop("telescope_publish", "telescope: exposure end -> OPD published",
        ("telescope", "exposure_end"), ("telescope", "published")),
    Hop("opd_transport", "OPD transport: telescope -> WFS",
        ("telescope", "published"), ("wfs", "received"), "opd"),
    Hop("wfs_compute", "WFS: OPD received -> image published",
        ("wfs", "received"), ("wfs", "published")),
    Hop("image_transport", "image transport: WFS -> RTC",
        ("wfs", "published"), ("rtc", "received"), "image"),
    Hop("rtc_compute", "RTC: image received -> command published",
        ("rtc", "received"), ("rtc", "published")),
    Hop("command_transport", "command transport: RTC -> DM",
        ("rtc", "published"), ("dm", "received"), "command"),
    Hop("end_to_end_ready", "end to end: exposure end -> command at DM",
        ("telescope", "exposure_end"), ("dm", "received")),
    Hop("dm_lateness", "DM: due -> applied (lateness)",
        ("dm", "due"), ("dm", "applied")),
    Hop("end_to_end_applied", "end to end: exposure end -> DM applied",
        ("telescope", "exposure_end"), ("dm", "applied")),
    Hop("surface_transport", "surface transport: DM -> WFS",
        ("dm", "applied"), ("wfs", "dm_received"), "surface"),
)

#: Statistics compared with the baseline, as (key in a stats dict, printed name).
RATIO_STATS = (("p50_ms", "p50"), ("p99_ms", "p99"), ("p999_ms", "p99.9"), ("max_ms", "max"))


def first_times(frames, times_s) -> tuple[np.ndarray, np.ndarray]:
    """Sorted unique frame indices and the time of each one's first occurrence.

    A node marks a frame on arrival, before it rejects a duplicate: the first
    mark is the one the frame's processing followed.
    """
    frames = np.asarray(frames, dtype=np.int64)
    unique, first = np.unique(frames, return_index=True)
    return unique, np.asarray(times_s, dtype=np.float64)[first]


def event(logs: dict, node: str, name: str) -> tuple[np.ndarray, np.ndarray]:
    """``(frames, times_s)`` of one node event (first occurrences); empty if never marked."""
    frames, times_s = logs.get(node, {}).get(name, (np.zeros(0, np.int64), np.zeros(0)))
    return first_times(frames, times_s)


def delays_s(start, end, frames=None) -> tuple[np.ndarray, np.ndarray]:
    """Frames present at both events (and in ``frames`` if given), and end - start for each.

    Parameters
    ----------
    start, end : tuple of arrays
        ``(frames, times_s)`` of the two events, as :func:`first_times` returns.
    frames : array, optional
        Keep only these frame indices (the steady-state window).
    """
    common, i_start, i_end = np.intersect1d(start[0], end[0], assume_unique=True, return_indices=True)
    delay = end[1][i_end] - start[1][i_start]
    if frames is not None:
        keep = np.isin(common, frames)
        common, delay = common[keep], delay[keep]
    return common, delay


def latency_stats(values_s) -> dict:
    """Count, mean and p50 / p99 / p99.9 / max of delays, in milliseconds (None when empty)."""
    values_s = np.asarray(values_s, dtype=np.float64)
    if values_s.size == 0:
        return {"count": 0, "mean_ms": None, "p50_ms": None, "p99_ms": None, "p999_ms": None, "max_ms": None}
    p50, p99, p999 = np.percentile(values_s, [50.0, 99.0, 99.9]) * 1e3
    return {"count": int(values_s.size), "mean_ms": float(values_s.mean() * 1e3), "p50_ms": float(p50),
            "p99_ms": float(p99), "p999_ms": float(p999), "max_ms": float(values_s.max() * 1e3)}


def steady_frames(logs: dict, warmup_s: float) -> np.ndarray:
    """Telescope frames whose exposure ended ``warmup_s`` or more after the first one's."""
    frames, exposure_end_s = event(logs, "telescope", "exposure_end")
    if frames.size == 0:
        return frames
    return frames[exposure_end_s >= exposure_end_s.min() + warmup_s]


def frame_period_jitter(logs: dict, rate_hz: float, warmup_s: float) -> dict:
    """Statistics of the telescope's frame period (diff of consecutive exposure ends).

    ``ticks_late`` counts exposure ends more than half a period after their slot
    on the ideal grid started at frame 0 (the telescope's own ``frames_late``);
    ``achieved_rate_hz`` is the mean rate over the whole run.
    """
    period_s = 1.0 / rate_hz
    frames, end_s = event(logs, "telescope", "exposure_end")
    out = {"nominal_period_ms": period_s * 1e3, "achieved_rate_hz": None, "ticks_late": 0,
           "mean_period_ms": None, "std_ms": None, "p99_abs_deviation_ms": None, "max_abs_deviation_ms": None}
    if frames.size < 2:
        return out
    out["achieved_rate_hz"] = float((frames[-1] - frames[0]) / (end_s[-1] - end_s[0]))
    slot_s = end_s[0] + (frames - frames[0]) * period_s
    out["ticks_late"] = int(np.count_nonzero(end_s - slot_s > 0.5 * period_s))
    steady = end_s >= end_s[0] + warmup_s
    # A period is only defined between consecutive frames (the telescope never skips one).
    consecutive = (np.diff(frames) == 1) & steady[1:]
    periods_s = np.diff(end_s)[consecutive]
    if periods_s.size:
        deviation_s = np.abs(periods_s - period_s)
        out.update(mean_period_ms=float(periods_s.mean() * 1e3), std_ms=float(periods_s.std() * 1e3),
                   p99_abs_deviation_ms=float(np.percentile(deviation_s, 99.0) * 1e3),
                   max_abs_deviation_ms=float(deviation_s.max() * 1e3))
    return out


def _answerable(logs: dict) -> tuple[tuple, tuple, np.ndarray]:
    """The telescope's exposure ends and the DM's applications (``(frames, times_s)`` each), and the frames
    up to the last one the DM applied: those after it were in flight when the run stopped."""
    published = event(logs, "telescope", "exposure_end")
    applied = event(logs, "dm", "applied")
    last_applied = int(applied[0].max()) if applied[0].size else -1
    return published, applied, published[0][published[0] <= last_applied]


def frame_accounting(logs: dict, rate_hz: float, delay_frames: float) -> dict:
    """Lost, late and not-ready-in-time frames over the whole run.

    - ``lost``: telescope frames the DM never applied, up to the last frame it
      applied; those after it (``unanswered_at_stop``) were in flight when the
      run stopped.
    - ``missing_at``: of the same frames, how many never reached each stage (the
      first stage with a gap is where frames were lost).
    - ``late``: applied more than half a frame after the due time (as the DM counts).
    - ``not_ready_in_time``: the command reached the DM ``delay_frames`` or more
      after the exposure end, i.e. after it was due.
    """
    period_s = 1.0 / rate_hz
    published, applied, answerable = _answerable(logs)
    stages = {"wfs": ("wfs", "received"), "rtc": ("rtc", "received"), "dm": ("dm", "received"),
              "applied": ("dm", "applied")}
    missing_at = {stage: int(np.count_nonzero(~np.isin(answerable, event(logs, *ev)[0])))
                  for stage, ev in stages.items()}
    _, lateness_s = delays_s(event(logs, "dm", "due"), applied)
    _, ready_s = delays_s(published, event(logs, "dm", "received"))
    late = int(np.count_nonzero(lateness_s > 0.5 * period_s))
    return {"published": int(published[0].size), "applied": int(applied[0].size),
            "lost": missing_at["applied"],
            "unanswered_at_stop": int(published[0].size - answerable.size),
            "missing_at": missing_at, "late": late,
            "late_fraction": late / max(int(applied[0].size), 1),
            "not_ready_in_time": int(np.count_nonzero(ready_s >= delay_frames * period_s))}


def loss_episodes(logs: dict, gap_frames: int = 20, lookback_frames: int = 20) -> dict:
    """The lost frames (never applied, as :func:`frame_accounting` counts them) grouped into episodes.

    Lost frames less than ``gap_frames`` apart are one episode. For each, the
    latest the telescope published a frame after its exposure end (its tick's
    lateness plus its own work), over the episode and the ``lookback_frames``
    before it: in a composed deployment one thread runs the whole chain, so a
    late tick says that thread was held up (busy with earlier frames, waiting
    for a core or the GIL) when the loss began.
    """
    published, applied, answerable = _answerable(logs)
    lost = answerable[~np.isin(answerable, applied[0])]
    if not lost.size:
        return {"episodes": 0, "first_frames": [], "lost": [], "publish_lateness_max_ms": []}
    breaks = np.flatnonzero(np.diff(lost) > gap_frames)
    starts, ends = np.r_[lost[0], lost[breaks + 1]], np.r_[lost[breaks], lost[-1]]
    frames, lateness_s = delays_s(published, event(logs, "telescope", "published"))
    worst_ms = []
    for start, end in zip(starts, ends):
        near = (frames >= start - lookback_frames) & (frames <= end)
        worst_ms.append(float(lateness_s[near].max()) * 1e3 if near.any() else None)
    return {"episodes": int(starts.size), "first_frames": starts.tolist(),
            "lost": [int(np.count_nonzero((lost >= a) & (lost <= b))) for a, b in zip(starts, ends)],
            "publish_lateness_max_ms": worst_ms}


def startup_ages(logs: dict, frames: int = 10) -> dict:
    """Age at the RTC (exposure end -> RTC received) of the first ``frames`` frames [ms], None for one it never got.

    Outside the steady window: what a cold start costs, which the hop statistics leave out.
    """
    ends = dict(zip(*event(logs, "telescope", "exposure_end")))
    received = dict(zip(*event(logs, "rtc", "received")))
    ages_ms = [(float(received[k] - ends[k]) * 1e3 if k in received and k in ends else None) for k in range(frames)]
    known = [age for age in ages_ms if age is not None]
    return {"ages_ms": ages_ms, "max_ms": max(known) if known else None}


def gc_pauses(logs: dict) -> dict:
    """Garbage collections the nodes' processes marked (``gc_start`` / ``gc_end``, frame = generation).

    ``eclips_common.node.run_nodes`` marks them in the time log of a process's first node.
    """
    durations_s = []
    for node_logs in logs.values():
        starts, ends = node_logs.get("gc_start"), node_logs.get("gc_end")
        if starts is None or ends is None:
            continue
        count = min(len(starts[1]), len(ends[1]))
        durations_s.extend(np.asarray(ends[1][:count]) - np.asarray(starts[1][:count]))
    durations_s = np.asarray(durations_s, dtype=np.float64)
    return {"collections": int(durations_s.size),
            "longest_ms": float(durations_s.max()) * 1e3 if durations_s.size else None,
            "over_1ms": int(np.count_nonzero(durations_s > 1e-3))}


def _stretches(values_s: np.ndarray, stall_s: float) -> dict:
    """Total, stretches over ``stall_s`` (count and sum) and longest [ms] of some durations [s]."""
    over = values_s[values_s > stall_s]
    return {"total_s": float(values_s.sum()), "over_stall": int(over.size), "over_stall_s": float(over.sum()),
            "longest_ms": float(values_s.max()) * 1e3 if values_s.size else None}


#: Events of a traced real-time thread (``eclips_common.scheduler.WallClockScheduler.trace``).
RT_EVENTS = ("rt_due", "rt_start", "rt_locked", "rt_end", "rt_cpu_start", "rt_cpu_end")


def realtime_threads(logs: dict, start_s: float, end_s: float, rate_hz: float, stall_s: float = 1e-3) -> dict:
    """Where each process's real-time thread spent the wall time of [start_s, end_s], from its action marks.

    Keyed by the node whose log holds the marks (a process's first logged node).
    Every action that started in the window counts, split into its wait for the
    process's lock (``rt_locked - rt_start``: an executor callback held it), its
    CPU (the thread's CPU clock) and the rest of its wall time, off a CPU inside
    the action (waiting for a core or the GIL, or blocked in a call). A *late
    start* is how long after it was both due and free (the previous action
    ended) the thread took an action: its wake-up from the timed wait, or the
    GIL taken back. Counts are of the stretches over ``stall_s``; an action whose
    CPU exceeded a frame period is counted apart. An empty window gives nothing.
    """
    out = {}
    if not end_s > start_s:
        return out
    period_s, span_s = 1.0 / rate_hz, end_s - start_s
    for node, node_logs in sorted(logs.items()):
        if not all(name in node_logs for name in RT_EVENTS):
            continue
        # Indices count up from 0, each marked once per event; an action cut off by the stop lacks its end.
        indices = functools.reduce(np.intersect1d, (node_logs[name][0] for name in RT_EVENTS))
        columns = {}
        for name in RT_EVENTS:
            frames, times = node_logs[name]
            columns[name] = np.asarray(times, dtype=np.float64)[np.searchsorted(frames, indices)]
        ready_s = np.maximum(columns["rt_due"][1:], columns["rt_end"][:-1])
        late_start_s = np.r_[0.0, np.maximum(columns["rt_start"][1:] - ready_s, 0.0)]
        inside = (columns["rt_start"] >= start_s) & (columns["rt_start"] <= end_s)
        col = {name: values[inside] for name, values in columns.items()}
        late_start_s = late_start_s[inside]
        lock_s = col["rt_locked"] - col["rt_start"]
        cpu_s = col["rt_cpu_end"] - col["rt_cpu_start"]
        off_cpu_s = np.maximum(col["rt_end"] - col["rt_locked"] - cpu_s, 0.0)

        out[node] = {"actions": int(inside.sum()), "span_s": span_s, "stall_ms": stall_s * 1e3,
                     "busy_fraction": float((col["rt_end"] - col["rt_start"]).sum()) / span_s,
                     "cpu_fraction": float(cpu_s.sum()) / span_s,
                     "cpu_per_frame_ms": float(cpu_s.sum()) / (span_s * rate_hz) * 1e3,
                     "actions_over_one_period_cpu": int(np.count_nonzero(cpu_s > period_s)),
                     "lock_wait": _stretches(lock_s, stall_s), "off_cpu": _stretches(off_cpu_s, stall_s),
                     "late_start": _stretches(late_start_s, stall_s)}
    return out


def loop_statistics(logs: dict, rate_hz: float, delay_frames: float, warmup_s: float) -> dict:
    """Every figure of one loop run: hop latencies, frame period, frame accounting.

    ``end_to_end_ready_frames`` is the exposure end -> command at DM latency in
    frames: below ``delay_frames`` the command is applied on time; the target is
    p99 under one frame.
    """
    period_s = 1.0 / rate_hz
    window = steady_frames(logs, warmup_s)
    hops = {}
    for hop in LOOP_HOPS:
        _, values_s = delays_s(event(logs, *hop.start), event(logs, *hop.end), window)
        hops[hop.key] = latency_stats(values_s)
    ready = hops["end_to_end_ready"]
    ready_frames = {key.replace("_ms", ""): (value * 1e-3 / period_s if value is not None else None)
                    for key, value in ready.items() if key.endswith("_ms")}
    frames, end_s = event(logs, "telescope", "exposure_end")
    steady_end_s = end_s[np.isin(frames, window)]
    return {
        "rate_hz": rate_hz, "delay_frames": delay_frames, "warmup_s": warmup_s,
        "window": {"frames": int(window.size),
                   "start_s": float(steady_end_s.min()) if steady_end_s.size else None,
                   "end_s": float(steady_end_s.max()) if steady_end_s.size else None},
        "hops": hops,
        "end_to_end_ready_frames": ready_frames,
        "p99_under_one_frame": ready_frames["p99"] is not None and ready_frames["p99"] < 1.0,
        "jitter": frame_period_jitter(logs, rate_hz, warmup_s),
        "frames": frame_accounting(logs, rate_hz, delay_frames),
        "loss_episodes": loss_episodes(logs),
        "gc": gc_pauses(logs),
        "startup": startup_ages(logs),
        "realtime_threads": (realtime_threads(logs, float(steady_end_s.min()), float(steady_end_s.max()), rate_hz)
                             if steady_end_s.size else {}),
    }


def baseline_statistics(ping_log: dict, pong_log: dict, payload_doubles, warmup_s: float) -> dict:
    """One-way latency of the ping-pong baseline, per payload size.

    The logs hold, for a payload of n doubles, ``ping_<n>_published`` (ping, after
    ``publish`` returned), ``ping_<n>_received`` (pong, on arrival) and
    ``pong_<n>_received`` (ping, the answer back). One way is pong arrival -
    ping publish, both on this machine's wall clock; messages published in the
    first ``warmup_s`` of a size are left out, as the loop's first frames are.
    """
    logs = {"ping": ping_log, "pong": pong_log}
    out = {}
    for n in payload_doubles:
        published = event(logs, "ping", f"ping_{n}_published")
        steady = published[0][published[1] >= published[1].min() + warmup_s] if published[0].size else published[0]
        received_frames, one_way_s = delays_s(published, event(logs, "pong", f"ping_{n}_received"), steady)
        _, round_trip_s = delays_s(published, event(logs, "ping", f"pong_{n}_received"), steady)
        out[int(n)] = {"payload_doubles": int(n), "sent": int(steady.size),
                       "lost": int(steady.size - received_frames.size),
                       "one_way": latency_stats(one_way_s), "round_trip": latency_stats(round_trip_s)}
    return out


def ratios_to_baseline(stats: dict, baseline: dict) -> dict:
    """``stats / baseline`` for p50, p99, p99.9 and max (None where either is missing or zero)."""
    out = {}
    for key, _ in RATIO_STATS:
        value, base = stats.get(key), baseline.get(key)
        out[key.replace("_ms", "")] = value / base if value is not None and base else None
    return out


def summed_baseline(baselines) -> dict:
    """The statistic-by-statistic sum of several baselines (the transport floor of a chain of hops)."""
    out = {}
    for key, _ in RATIO_STATS:
        values = [b.get(key) for b in baselines]
        out[key] = sum(values) if values and all(v is not None for v in values) else None
    return out


def cpu_shares(sample_times_s, cpu_s: dict, start_s: float, end_s: float) -> dict:
    """Mean CPU use of each process over ``[start_s, end_s]``, in cores (1.0 = one core busy).

    Parameters
    ----------
    sample_times_s : array
        Wall-clock times of the samples, increasing.
    cpu_s : dict
        ``{name: cumulative CPU seconds at each sample}``.
    start_s, end_s : float
        The window; it is measured between the first and the last sample inside it.

    Returns
    -------
    dict
        ``{name: share or None}`` (None when fewer than two samples fall inside),
        and ``window_s``, the time actually measured.
    """
    t = np.asarray(sample_times_s, dtype=np.float64)
    inside = np.flatnonzero((t >= start_s) & (t <= end_s))
    if inside.size < 2:
        return {**{name: None for name in cpu_s}, "window_s": None}
    i0, i1 = inside[0], inside[-1]
    span_s = t[i1] - t[i0]
    return {**{name: float((np.asarray(v)[i1] - np.asarray(v)[i0]) / span_s) for name, v in cpu_s.items()},
            "window_s": float(span_s)}


def others_share(cpu: dict, tolerance: float = 0.05) -> float | None:
    """CPU of the machine's other processes, in cores: its busy time less the run's processes'.

    ``cpu`` is `cpu_shares` of ``machine_busy``, ``loop_total``, ``recorder`` (None when
    not recording) and ``harness``. The machine's busy time is the kernel's tick count
    (/proc/stat), the processes' their own run time: a machine count more than
    ``tolerance`` cores below theirs (seen once: -0.83) says nothing of the others, and
    gives None.
    """
    others = cpu["machine_busy"] - cpu["loop_total"] - (cpu.get("recorder") or 0.0) - cpu["harness"]
    return others if others >= -tolerance else None


def sustained(stats: dict, node_lost: int, completed: bool, rate_tolerance: float = 0.01,
              opened: str | None = None) -> tuple[bool, str]:
    """Whether a run held its rate: no lost frame, the telescope kept the nominal rate, the loop stayed closed.

    Parameters
    ----------
    stats : dict
        :func:`loop_statistics` of the run.
    node_lost : int
        Sum of the nodes' own ``frames_lost`` counters.
    completed : bool
        Every node ran to the end and stopped cleanly.
    rate_tolerance : float
        Relative shortfall of the achieved frame rate still accepted: an overloaded
        telescope timer skips ticks, which loses no frame but does not hold the rate.
    opened : str, optional
        The RTC's message when it opened the loop (``StatusMonitor.opened``): every later
        frame is still answered, by a flat command, so nothing else shows it.

    Returns
    -------
    (bool, str)
        The verdict and, when it fails, why.
    """
    frames, achieved_hz = stats["frames"], stats["jitter"]["achieved_rate_hz"]
    reasons = []
    if not completed:
        reasons.append("run did not complete")
    if frames["lost"] or frames["unanswered_at_stop"]:
        reasons.append(f"{frames['lost']} lost, {frames['unanswered_at_stop']} unanswered at stop")
    if node_lost:
        reasons.append(f"nodes counted {node_lost} lost")
    if opened:
        reasons.append(f"the RTC opened the loop ({opened})")
    if achieved_hz is None:
        reasons.append("fewer than two frames")
    elif achieved_hz < (1.0 - rate_tolerance) * stats["rate_hz"]:
        reasons.append(f"telescope achieved {achieved_hz:.1f} Hz")
    return not reasons, "; ".join(reasons)


def search_max_rate(passes, start_hz: float, min_hz: float, max_hz: float, tolerance: float):
    """Highest rate at which ``passes(rate_hz)`` holds: doubling (or halving), then bisection.

    From ``start_hz`` the rate doubles while runs pass (halves while they fail),
    capped to ``[min_hz, max_hz]``; then the interval between the highest pass and
    the lowest failure is bisected until it is narrower than ``tolerance`` times
    the pass. Rates are whole hertz.

    Returns
    -------
    (float or None, list of (rate_hz, passed))
        The highest rate that passed (None if even ``min_hz`` failed) and every try in order.
    """
    tries = []

    def attempt(rate_hz: float) -> bool:
        ok = bool(passes(rate_hz))
        tries.append((rate_hz, ok))
        return ok

    rate_hz = float(round(min(max(start_hz, min_hz), max_hz)))
    low, high = (rate_hz, None) if attempt(rate_hz) else (None, rate_hz)
    while high is None:
        step_hz = float(round(min(low * 2.0, max_hz)))
        if step_hz <= low:
            return low, tries
        low, high = (step_hz, None) if attempt(step_hz) else (low, step_hz)
    while low is None:
        step_hz = float(round(max(high / 2.0, min_hz)))
        if step_hz >= high:
            return None, tries
        low, high = (step_hz, high) if attempt(step_hz) else (None, step_hz)
    while high - low > tolerance * low:
        mid_hz = float(round((low + high) / 2.0))
        if mid_hz in (low, high):
            break
        low, high = (mid_hz, high) if attempt(mid_hz) else (low, mid_hz)
    return low, tries
