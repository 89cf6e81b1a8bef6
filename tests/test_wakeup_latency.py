"""The machine wake-up benchmark (benchmarks/wakeup_latency.py): its stall accounting on known answers, one short run."""
import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "wakeup_latency.py"
_SPEC = importlib.util.spec_from_file_location("wakeup_latency", _PATH)
wakeup_latency = importlib.util.module_from_spec(_SPEC)
sys.modules["wakeup_latency"] = wakeup_latency
_SPEC.loader.exec_module(wakeup_latency)

PERIOD_S = 1e-3


def stall_trace(start: int, stall_s: float, count: int = 200) -> np.ndarray:
    """Wake-ups 50 us late, with one stall: the catch-up wake-ups after it late by what is left of it."""
    lateness_s = np.full(count, 50e-6)
    j = 0
    while stall_s - j * PERIOD_S > 0 and start + j < count:
        lateness_s[start + j] = stall_s - j * PERIOD_S
        j += 1
    return lateness_s


def test_a_stall_past_the_budget_costs_the_frames_due_in_its_excess():
    # 24.5 ms at 1 kHz with a 10-frame budget: the first 15 frames due are older than 10 ms.
    assert wakeup_latency.frames_past_budget(stall_trace(50, 24.5e-3), PERIOD_S, 10) == 15


def test_a_stall_within_the_budget_costs_nothing_and_stalls_are_counted_once():
    assert wakeup_latency.frames_past_budget(stall_trace(50, 9.5e-3), PERIOD_S, 10) == 0
    two = stall_trace(20, 12.5e-3)
    two[120:] = stall_trace(0, 29.5e-3, 80)
    assert wakeup_latency.frames_past_budget(two, PERIOD_S, 10) == 3 + 20


def test_summary_gives_the_ceiling_the_longest_stall_allows():
    summary = wakeup_latency.lateness_summary(stall_trace(50, 24.5e-3), PERIOD_S, 10)
    assert summary["max_ms"] == pytest.approx(24.5)
    assert summary["max_rate_covering_longest_hz"] == pytest.approx(10 / 24.5e-3)
    assert summary["over_ms"]["20"] == 5 and summary["over_ms"]["50"] == 0
    assert summary["frames_past_budget"] == 15


@pytest.mark.parametrize("bad", [np.zeros((2, 2)), np.array([])])
def test_bad_traces_are_refused(bad):
    with pytest.raises(ValueError):
        wakeup_latency.lateness_summary(bad, PERIOD_S, 10)
    with pytest.raises(ValueError, match="period_s"):
        wakeup_latency.frames_past_budget(np.zeros(3), 0.0, 10)


def test_a_short_run_writes_every_cpu_s_summary(tmp_path, capsys):
    output = tmp_path / "wakeup.json"
    assert wakeup_latency.main(["--rate-hz", "200", "--duration-s", "0.3", "--output", str(output)]) == 0
    report = json.loads(output.read_text())
    (run,) = report["runs"]
    assert run["scheduler"] == "CFS" and run["cpus"]
    for summary in run["cpus"].values():
        assert summary["wakeups"] == 60 and summary["p50_ms"] >= 0
    assert "ceiling" in capsys.readouterr().out


def test_bad_arguments_are_named():
    with pytest.raises(SystemExit):
        wakeup_latency.main(["--rate-hz", "0"])
    with pytest.raises(SystemExit):
        wakeup_latency.main(["--realtime-priority", "99"])
