"""The statistics of the loop benchmark (benchmarks/loop_stats.py) on synthetic time logs with known answers."""
import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "loop_stats.py"
_SPEC = importlib.util.spec_from_file_location("loop_stats", _PATH)
loop_stats = importlib.util.module_from_spec(_SPEC)
# Registered before it runs: its dataclass looks its own module up by name.
sys.modules["loop_stats"] = loop_stats
_SPEC.loader.exec_module(loop_stats)

RATE_HZ = 1000.0
PERIOD_S = 1.0 / RATE_HZ
DELAY_FRAMES = 1.5
# Constant per-hop delays of the synthetic loop [s].
DELAYS_S = {"telescope_publish": 50e-6, "opd_transport": 300e-6, "wfs_compute": 200e-6,
            "image_transport": 150e-6, "rtc_compute": 100e-6, "command_transport": 120e-6,
            "dm_lateness": 80e-6, "surface_transport": 250e-6}
# A wall-clock epoch, as time.time() gives: its doubles resolve 0.24 us, hence 1 us tolerances.
T0_S = 1.8e9


def synthetic_logs(num_frames=2000, lost=(), late=(), tail=0, duplicated=()):
    """Time logs of a loop whose every hop takes DELAYS_S.

    ``lost`` frames never reach the WFS; ``late`` frames are applied 0.7 frame
    after due; the last ``tail`` frames are published but never answered;
    ``duplicated`` frames reach the DM twice (a safe-state command), the second
    time 5 frames later.
    """
    d = DELAYS_S
    k = np.arange(num_frames)
    end_s = T0_S + (k + 1) * PERIOD_S
    published_s = end_s + d["telescope_publish"]
    at_wfs = ~np.isin(k, list(lost)) & (k < num_frames - tail)
    wfs_in = published_s + d["opd_transport"]
    wfs_out = wfs_in + d["wfs_compute"]
    rtc_in = wfs_out + d["image_transport"]
    rtc_out = rtc_in + d["rtc_compute"]
    dm_in = rtc_out + d["command_transport"]
    due_s = end_s + DELAY_FRAMES * PERIOD_S
    applied_s = due_s + np.where(np.isin(k, list(late)), 0.7 * PERIOD_S, d["dm_lateness"])
    surface_s = applied_s + d["surface_transport"]
    kk = k[at_wfs]
    dup = np.asarray(sorted(duplicated), dtype=np.int64)

    def at(times_s, extra_s=None):
        frames, times = kk, times_s[at_wfs]
        if extra_s is not None and dup.size:
            frames, times = np.concatenate([frames, dup]), np.concatenate([times, extra_s[dup] + 5 * PERIOD_S])
        return frames, times

    return {
        "telescope": {"exposure_end": (k, end_s), "published": (k, published_s)},
        "wfs": {"received": at(wfs_in), "published": at(wfs_out), "dm_received": at(surface_s, surface_s)},
        "rtc": {"received": at(rtc_in), "published": at(rtc_out)},
        "dm": {"received": at(dm_in, dm_in), "due": at(due_s, due_s), "applied": at(applied_s, applied_s)},
    }


def test_latency_stats_percentiles_of_a_known_distribution():
    stats = loop_stats.latency_stats(np.arange(1, 1001) * 1e-3)
    assert stats["count"] == 1000
    assert stats["p50_ms"] == pytest.approx(500.5)
    assert stats["p99_ms"] == pytest.approx(990.01)
    assert stats["p999_ms"] == pytest.approx(999.001)
    assert stats["max_ms"] == pytest.approx(1000.0)
    assert loop_stats.latency_stats([])["p50_ms"] is None


def test_constant_delays_give_every_hop_its_delay_and_the_end_to_end_sum():
    stats = loop_stats.loop_statistics(synthetic_logs(), RATE_HZ, DELAY_FRAMES, warmup_s=0.5)
    assert stats["window"]["frames"] == 1500   # frames 500..1999: 0.5 s after the first exposure end
    for key, delay_s in DELAYS_S.items():
        hop = stats["hops"][key]
        assert hop["count"] == 1500, key
        for stat in ("p50_ms", "p99_ms", "p999_ms", "max_ms"):
            assert hop[stat] == pytest.approx(delay_s * 1e3, abs=1e-3), (key, stat)
    ready_s = sum(DELAYS_S[k] for k in ("telescope_publish", "opd_transport", "wfs_compute", "image_transport",
                                        "rtc_compute", "command_transport"))
    assert stats["hops"]["end_to_end_ready"]["p99_ms"] == pytest.approx(ready_s * 1e3, abs=1e-3)
    assert stats["end_to_end_ready_frames"]["p99"] == pytest.approx(ready_s / PERIOD_S, abs=1e-3)
    assert stats["p99_under_one_frame"]
    applied_s = DELAY_FRAMES * PERIOD_S + DELAYS_S["dm_lateness"]
    assert stats["hops"]["end_to_end_applied"]["max_ms"] == pytest.approx(applied_s * 1e3, abs=1e-3)
    frames = stats["frames"]
    assert (frames["published"], frames["lost"], frames["late"], frames["unanswered_at_stop"]) == (2000, 0, 0, 0)
    assert frames["not_ready_in_time"] == 0


def test_a_missing_frame_is_lost_where_it_went_missing_and_the_tail_is_not():
    logs = synthetic_logs(lost=(700, 701), tail=3)
    frames = loop_stats.frame_accounting(logs, RATE_HZ, DELAY_FRAMES)
    assert frames["lost"] == 2
    assert frames["unanswered_at_stop"] == 3
    assert frames["missing_at"] == {"wfs": 2, "rtc": 2, "dm": 2, "applied": 2}
    # A frame that reached the DM but was never applied is lost at the last stage only.
    dm_frames, dm_times = logs["dm"]["applied"]
    logs["dm"]["applied"] = (dm_frames[dm_frames != 900], dm_times[dm_frames != 900])
    frames = loop_stats.frame_accounting(logs, RATE_HZ, DELAY_FRAMES)
    assert frames["lost"] == 3
    assert frames["missing_at"] == {"wfs": 2, "rtc": 2, "dm": 2, "applied": 3}
    # The lost frames are simply absent from the hop statistics.
    stats = loop_stats.loop_statistics(logs, RATE_HZ, DELAY_FRAMES, warmup_s=0.0)
    assert stats["hops"]["opd_transport"]["count"] == 2000 - 2 - 3


def test_lost_frames_are_grouped_into_episodes_with_the_telescope_s_worst_lateness_before_each():
    logs = synthetic_logs(lost=[100, 101, 110, 500, 900, 915, 916])
    frames, published_s = logs["telescope"]["published"]
    published_s = published_s.copy()
    published_s[95] += 6e-3      # the tick before the first episode ran 6 ms late
    published_s[480] += 3e-3     # within 20 frames before the second
    published_s[700] += 9e-3     # far from any episode: not counted
    logs["telescope"]["published"] = (frames, published_s)
    episodes = loop_stats.loss_episodes(logs)
    assert episodes["episodes"] == 3
    assert episodes["first_frames"] == [100, 500, 900] and episodes["lost"] == [3, 1, 3]
    assert episodes["publish_lateness_max_ms"] == pytest.approx(
        [6.0 + DELAYS_S["telescope_publish"] * 1e3, 3.0 + DELAYS_S["telescope_publish"] * 1e3,
         DELAYS_S["telescope_publish"] * 1e3], abs=1e-3)
    assert loop_stats.loss_episodes(synthetic_logs())["episodes"] == 0


def test_a_node_process_marks_its_collections_in_its_time_log_and_the_benchmark_reads_them(tmp_path):
    import gc

    from eclips_common.node import _gc_marks
    from eclips_common.timing_log import FrameTimeLog, load_time_log
    times = FrameTimeLog(str(tmp_path / "dm.npz"))
    mark = _gc_marks(times)
    gc.callbacks.append(mark)
    try:
        cycle = []
        cycle.append(cycle)
        del cycle
        gc.collect(1)
        gc.collect(2)
    finally:
        gc.callbacks.remove(mark)
    pauses = loop_stats.gc_pauses({"dm": load_time_log(times.save())})
    assert pauses["collections"] == 2 and pauses["longest_ms"] >= 0
    assert list(load_time_log(tmp_path / "dm.npz")["gc_start"][0]) == [1, 2]


def test_start_up_ages_at_the_rtc_of_the_first_frames():
    logs = synthetic_logs(lost=[2])
    frames, received_s = logs["rtc"]["received"]
    received_s = received_s.copy()
    received_s[frames == 1] += 5e-3
    logs["rtc"]["received"] = (frames, received_s)
    startup = loop_stats.startup_ages(logs, frames=4)
    hop_ms = 1e3 * (DELAYS_S["telescope_publish"] + DELAYS_S["opd_transport"] + DELAYS_S["wfs_compute"]
                    + DELAYS_S["image_transport"])
    assert startup["ages_ms"][2] is None
    assert startup["ages_ms"][0] == pytest.approx(hop_ms, abs=1e-3)
    assert startup["max_ms"] == pytest.approx(hop_ms + 5.0, abs=1e-3)


def test_garbage_collection_pauses_from_every_log_that_marked_them():
    logs = synthetic_logs()
    assert loop_stats.gc_pauses(logs) == {"collections": 0, "longest_ms": None, "over_1ms": 0}
    logs["telescope"]["gc_start"] = (np.array([0, 2]), T0_S + np.array([0.1, 0.5]))
    logs["telescope"]["gc_end"] = (np.array([0, 2]), T0_S + np.array([0.1002, 0.5031]))
    logs["rtc"]["gc_start"] = (np.array([1]), T0_S + np.array([0.2]))
    logs["rtc"]["gc_end"] = (np.array([1]), T0_S + np.array([0.2008]))
    pauses = loop_stats.gc_pauses(logs)
    assert pauses["collections"] == 3 and pauses["over_1ms"] == 1
    assert pauses["longest_ms"] == pytest.approx(3.1, abs=1e-3)


def test_a_frame_applied_more_than_half_a_frame_after_due_is_late():
    frames = loop_stats.frame_accounting(synthetic_logs(late=(10, 1200)), RATE_HZ, DELAY_FRAMES)
    assert frames["late"] == 2
    assert frames["late_fraction"] == pytest.approx(2 / 2000)
    assert frames["lost"] == 0


def test_a_command_reaching_the_dm_after_its_due_time_is_not_ready_in_time():
    logs = synthetic_logs()
    dm_frames, dm_in = logs["dm"]["received"]
    dm_in = dm_in.copy()
    dm_in[dm_frames == 42] = T0_S + 43 * PERIOD_S + DELAY_FRAMES * PERIOD_S + 1e-6
    logs["dm"]["received"] = (dm_frames, dm_in)
    frames = loop_stats.frame_accounting(logs, RATE_HZ, DELAY_FRAMES)
    assert frames["not_ready_in_time"] == 1


def test_the_first_mark_of_a_frame_counts_when_it_repeats():
    clean = loop_stats.loop_statistics(synthetic_logs(), RATE_HZ, DELAY_FRAMES, warmup_s=0.0)
    repeated = loop_stats.loop_statistics(synthetic_logs(duplicated=(100, 1500)), RATE_HZ, DELAY_FRAMES, 0.0)
    assert repeated["hops"] == clean["hops"]
    assert repeated["frames"] == clean["frames"]


def test_frame_period_jitter_of_alternating_periods():
    deviation_s = 40e-6
    k = np.arange(1001)
    # Every other exposure end is 40 us early: periods alternate T - d, T + d.
    end_s = T0_S + k * PERIOD_S - np.where(k % 2, deviation_s, 0.0)
    jitter = loop_stats.frame_period_jitter({"telescope": {"exposure_end": (k, end_s)}}, RATE_HZ, warmup_s=0.0)
    assert jitter["mean_period_ms"] == pytest.approx(1.0, abs=1e-6)
    assert jitter["std_ms"] == pytest.approx(deviation_s * 1e3, abs=1e-3)
    assert jitter["max_abs_deviation_ms"] == pytest.approx(deviation_s * 1e3, abs=1e-3)
    assert jitter["p99_abs_deviation_ms"] == pytest.approx(deviation_s * 1e3, abs=1e-3)
    assert jitter["achieved_rate_hz"] == pytest.approx(RATE_HZ, rel=1e-6)
    assert jitter["ticks_late"] == 0
    # One tick 0.6 frame late is counted late, as the telescope counts it.
    end_s[500] += 0.6 * PERIOD_S
    jitter = loop_stats.frame_period_jitter({"telescope": {"exposure_end": (k, end_s)}}, RATE_HZ, warmup_s=0.0)
    assert jitter["ticks_late"] == 1
    assert jitter["max_abs_deviation_ms"] == pytest.approx(0.6 + deviation_s * 1e3, abs=1e-3)


def test_baseline_one_way_latency_per_payload_with_warmup_and_a_lost_message():
    k = np.arange(300)
    sent_s = T0_S + k * 0.01
    one_way_s = {16384: 400e-6, 10: 150e-6}
    ping, pong = {}, {}
    for n, delay_s in one_way_s.items():
        ping[f"ping_{n}_published"] = (k, sent_s)
        kept = k != 250
        pong[f"ping_{n}_received"] = (k[kept], sent_s[kept] + delay_s)
        ping[f"pong_{n}_received"] = (k[kept], sent_s[kept] + 2 * delay_s)
    stats = loop_stats.baseline_statistics(ping, pong, [16384, 10], warmup_s=1.0)
    for n, delay_s in one_way_s.items():
        assert stats[n]["sent"] == 200   # the first second (100 messages) is warm-up
        assert stats[n]["lost"] == 1
        assert stats[n]["one_way"]["p99_ms"] == pytest.approx(delay_s * 1e3, abs=1e-3)
        assert stats[n]["round_trip"]["p50_ms"] == pytest.approx(2 * delay_s * 1e3, abs=1e-3)


def test_ratios_to_the_baseline_and_the_summed_transport_floor():
    hop = {"p50_ms": 1.0, "p99_ms": 3.0, "p999_ms": 6.0, "max_ms": None}
    base = {"p50_ms": 0.5, "p99_ms": 1.0, "p999_ms": 0.0, "max_ms": 2.0}
    assert loop_stats.ratios_to_baseline(hop, base) == {"p50": 2.0, "p99": 3.0, "p999": None, "max": None}
    floor = loop_stats.summed_baseline([base, {"p50_ms": 0.25, "p99_ms": 0.5, "p999_ms": 1.0, "max_ms": 1.0}])
    assert floor == {"p50_ms": 0.75, "p99_ms": 1.5, "p999_ms": 1.0, "max_ms": 3.0}


def test_cpu_shares_over_the_samples_inside_the_window():
    t = T0_S + np.arange(0.0, 10.0, 0.25)
    # Start-up at a full core for 2 s, then 0.4 core; the machine has 1.5 cores busy throughout.
    node_s = np.where(t - T0_S < 2.0, t - T0_S, 2.0 + 0.4 * (t - T0_S - 2.0))
    shares = loop_stats.cpu_shares(t, {"wfs": node_s, "machine_busy": 1.5 * (t - T0_S)}, T0_S + 3.1, T0_S + 8.9)
    assert shares["wfs"] == pytest.approx(0.4)
    assert shares["machine_busy"] == pytest.approx(1.5)
    assert shares["window_s"] == pytest.approx(5.5)   # samples 3.25 .. 8.75
    assert loop_stats.cpu_shares(t, {"wfs": node_s}, T0_S + 3.1, T0_S + 3.3)["wfs"] is None


def test_other_processes_share_is_the_machine_s_less_the_run_s_or_unknown_when_below_it():
    cpu = {"machine_busy": 1.6, "loop_total": 0.9, "recorder": 0.3, "harness": 0.1}
    assert loop_stats.others_share(cpu) == pytest.approx(0.3)
    assert loop_stats.others_share({**cpu, "recorder": None}) == pytest.approx(0.6)
    assert loop_stats.others_share({**cpu, "machine_busy": 1.28}) == pytest.approx(-0.02)  # tick rounding
    assert loop_stats.others_share({**cpu, "machine_busy": 0.51}) is None


@pytest.mark.parametrize("threshold_hz", [50.0, 300.0, 1000.0, 2999.0, 5000.0])
def test_max_rate_search_finds_the_threshold_within_tolerance(threshold_hz):
    tolerance = 0.1
    best, tries = loop_stats.search_max_rate(lambda r: r <= threshold_hz, start_hz=1000.0, min_hz=50.0,
                                             max_hz=8000.0, tolerance=tolerance)
    assert threshold_hz / (1 + tolerance) <= best <= threshold_hz
    assert all(ok == (rate <= threshold_hz) for rate, ok in tries)
    assert len(tries) == len({rate for rate, _ in tries}) <= 10


def test_max_rate_search_limits():
    best, tries = loop_stats.search_max_rate(lambda r: True, 1000.0, 50.0, 6000.0, 0.1)
    assert best == 6000.0 and [r for r, _ in tries] == [1000.0, 2000.0, 4000.0, 6000.0]
    best, tries = loop_stats.search_max_rate(lambda r: False, 1000.0, 100.0, 8000.0, 0.1)
    assert best is None and [r for r, _ in tries] == [1000.0, 500.0, 250.0, 125.0, 100.0]


def test_sustained_needs_no_lost_frame_and_the_nominal_rate():
    stats = loop_stats.loop_statistics(synthetic_logs(), RATE_HZ, DELAY_FRAMES, warmup_s=0.5)
    assert loop_stats.sustained(stats, node_lost=0, completed=True) == (True, "")
    ok, reason = loop_stats.sustained(stats, node_lost=2, completed=True)
    assert not ok and "nodes counted 2 lost" in reason
    lost = loop_stats.loop_statistics(synthetic_logs(lost=(5,)), RATE_HZ, DELAY_FRAMES, warmup_s=0.5)
    assert not loop_stats.sustained(lost, 0, True)[0]
    slow = loop_stats.loop_statistics(synthetic_logs(), RATE_HZ * 1.05, DELAY_FRAMES, warmup_s=0.5)
    ok, reason = loop_stats.sustained(slow, 0, True)
    assert not ok and "achieved" in reason
    assert not loop_stats.sustained(stats, 0, completed=False)[0]
    # An opened loop answers every frame with a flat command: nothing is lost, nothing is corrected.
    ok, reason = loop_stats.sustained(stats, 0, True, opened="loop opened at frame 5423: residual 1068.0 pm rms")
    assert not ok and "the RTC opened the loop (loop opened at frame 5423" in reason


def _rt_log(rows):
    """A traced thread's marks from (due, start, locked, end, cpu) rows [s], indexed 0, 1, ..."""
    columns = np.asarray(rows, dtype=np.float64).T
    index = np.arange(len(rows))
    due, start, locked, end, cpu_s = columns
    cpu_start = np.cumsum(np.r_[0.0, cpu_s[:-1]]) + 10.0
    return {"rt_due": (index, T0_S + due), "rt_start": (index, T0_S + start), "rt_locked": (index, T0_S + locked),
            "rt_end": (index, T0_S + end), "rt_cpu_start": (index, cpu_start), "rt_cpu_end": (index, cpu_start + cpu_s)}


def test_the_real_time_thread_split_into_cpu_off_cpu_lock_waits_and_late_starts():
    ms = 1e-3
    rows = [
        (0.0, 0.1 * ms, 0.1 * ms, 0.9 * ms, 0.8 * ms),   # on time after a 0.1 ms wake-up, all CPU
        (1.0 * ms, 3.0 * ms, 5.0 * ms, 6.0 * ms, 0.5 * ms),   # woke 2 ms late, 2 ms for the lock, 0.5 ms off CPU
        (2.0 * ms, 6.0 * ms, 6.0 * ms, 9.0 * ms, 1.2 * ms),   # due while the previous ran: free at 6 ms, no late start
        (9.5 * ms, 9.5 * ms, 9.5 * ms, 9.6 * ms, 0.1 * ms),
        (50 * ms, 50 * ms, 50 * ms, 51 * ms, 1.0 * ms),       # after the window
    ]
    logs = {"dm": _rt_log(rows), "wfs": {"received": (np.arange(2), T0_S + np.zeros(2))}}
    threads = loop_stats.realtime_threads(logs, T0_S, T0_S + 10 * ms, rate_hz=1000.0)
    assert list(threads) == ["dm"]
    thread = threads["dm"]
    assert thread["actions"] == 4
    # Wall-clock doubles near T0_S resolve 0.24 us: 1e-4 of a 10 ms window.
    assert thread["busy_fraction"] == pytest.approx((0.8 + 3.0 + 3.0 + 0.1) / 10, abs=1e-4)
    assert thread["cpu_fraction"] == pytest.approx((0.8 + 0.5 + 1.2 + 0.1) / 10, abs=1e-4)
    assert thread["cpu_per_frame_ms"] == pytest.approx(0.26, abs=1e-6)
    assert thread["actions_over_one_period_cpu"] == 1
    assert thread["lock_wait"]["total_s"] == pytest.approx(2 * ms, abs=1e-6)
    assert thread["lock_wait"]["over_stall"] == 1
    assert thread["off_cpu"]["total_s"] == pytest.approx((0.5 + 1.8) * ms, abs=1e-6)
    assert thread["off_cpu"]["longest_ms"] == pytest.approx(1.8, abs=1e-3)
    assert thread["late_start"]["total_s"] == pytest.approx(2 * ms, abs=1e-6)
    assert thread["late_start"]["over_stall"] == 1
    assert thread["late_start"]["longest_ms"] == pytest.approx(2.0, abs=1e-3)


def test_an_action_cut_off_by_the_stop_is_left_out_and_a_log_without_marks_gives_nothing():
    ms = 1e-3
    log = _rt_log([(0.0, 0.0, 0.0, 1 * ms, 1 * ms), (1 * ms, 1 * ms, 1 * ms, 2 * ms, 1 * ms)])
    log["rt_end"] = (log["rt_end"][0][:1], log["rt_end"][1][:1])
    log["rt_cpu_end"] = (log["rt_cpu_end"][0][:1], log["rt_cpu_end"][1][:1])
    thread = loop_stats.realtime_threads({"dm": log}, T0_S, T0_S + 2 * ms, rate_hz=1000.0)["dm"]
    assert thread["actions"] == 1
    assert loop_stats.realtime_threads(synthetic_logs(), T0_S, T0_S + 1.0, rate_hz=1000.0) == {}
    assert loop_stats.realtime_threads({"dm": log}, T0_S, T0_S, rate_hz=1000.0) == {}   # a one-frame window


def test_a_traced_scheduler_marks_each_action_and_the_benchmark_tells_cpu_from_waiting(tmp_path):
    import threading
    import time

    from eclips_common.scheduler import WallClockScheduler
    from eclips_common.timing_log import FrameTimeLog, load_time_log
    times = FrameTimeLog(str(tmp_path / "dm.npz"))
    lock = threading.Lock()
    scheduler = WallClockScheduler(lock=lock)
    scheduler.trace(times)
    done = threading.Event()

    def spin():
        end = time.thread_time() + 0.03
        while time.thread_time() < end:
            pass

    start_s = time.time() + 0.05
    scheduler.call_at(start_s, spin)
    scheduler.call_at(start_s + 0.001, lambda: time.sleep(0.03))
    scheduler.call_at(start_s + 0.002, done.set)
    with lock:   # the second action waits for the lock the executor would hold
        time.sleep(0.11)
    assert done.wait(2.0)
    scheduler.stop()
    logs = {"dm": load_time_log(times.save())}
    assert list(logs["dm"]["rt_start"][0]) == [0, 1, 2]
    thread = loop_stats.realtime_threads(logs, start_s - 1.0, start_s + 1.0, rate_hz=1000.0)["dm"]
    assert thread["actions"] == 3
    assert thread["lock_wait"]["longest_ms"] >= 40   # the lock was held until 0.11 s, the first action began at 0.05 s
    assert 25 <= thread["off_cpu"]["longest_ms"] < 200   # the sleeping action
    assert thread["cpu_fraction"] * 2.0 >= 0.025   # the spinning one
    assert thread["actions_over_one_period_cpu"] >= 1
    untraced = FrameTimeLog("")
    scheduler = WallClockScheduler()
    scheduler.trace(untraced)
    scheduler.call_at(time.time(), done.clear)
    scheduler.stop()
    assert untraced.arrays() == {}


def test_the_benchmark_refuses_a_record_decimation_the_nodes_would_refuse(capsys, monkeypatch):
    monkeypatch.syspath_prepend(str(_PATH.parent))
    spec = importlib.util.spec_from_file_location("bench_loop", _PATH.parent / "bench_loop.py")
    bench_loop = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench_loop)
    assert bench_loop.parse_args(["--record-decimation", "1000"]).record_decimation == 1000
    for bad in ("-1", "1000001"):
        with pytest.raises(SystemExit) as exit_info:
            bench_loop.parse_args(["--record-decimation", bad])
        assert exit_info.value.code == 2
        assert f"--record-decimation must be in 0..1000000 (0: no full frame), got {bad}" in capsys.readouterr().err
