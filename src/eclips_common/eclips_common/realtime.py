"""Real-time (SCHED_FIFO) scheduling of the loop's node processes.

With the default Linux scheduler four busy processes on two cores wait for each
other in time slices of milliseconds: at 500 Hz on this project's two-core
machine the command reached the DM at p99 7.4 frames and the loop diverged; with
every thread of every node under SCHED_FIFO the same run held, at p99 1.3 frames,
each transport hop within 1.0-1.7x of a bare ping-pong (docs/performance.md).
Real AO RTCs run the same way (CACAO/milk: SCHED_FIFO processes).

Priorities follow the loop: the telescope and the DM are the physics (their
times are the experiment's clock), so they come first; then the RTC before the
WFS, so that a frame in flight is finished before the next one is started; the
recorder last. When the loop needs more CPU than there is, the WFS falls behind
and loses frames, and says so.

SCHED_FIFO needs CAP_SYS_NICE or an rtprio limit (``ulimit -r``; e.g. a line
``@realtime - rtprio 90`` in ``/etc/security/limits.d/``). Off by default.
"""
from __future__ import annotations

import os

from .params import Param

#: SCHED_FIFO priorities used for the loop, highest first, relative to a base
#: priority: ``loop_priorities(base)[node] = base + offset``.
PRIORITY_OFFSETS = {"telescope": 4, "dm": 3, "rtc": 2, "wfs": 1, "recorder": 0}

# 99 is the kernel's own watchdog/migration level: stay below it.
MAX_PRIORITY = 98

REALTIME_PRIORITY = Param("realtime_priority", 0, "SCHED_FIFO priority of every thread of the node "
                          f"(1..{MAX_PRIORITY}); 0 = the normal scheduler", min_value=0, max_value=MAX_PRIORITY)


def loop_priorities(base: int) -> dict[str, int]:
    """Per-node SCHED_FIFO priorities for a base priority (0: all off).

    Raises
    ------
    ValueError
        If ``base`` is negative or the highest priority would pass ``MAX_PRIORITY``.
    """
    if base == 0:
        return {name: 0 for name in PRIORITY_OFFSETS}
    highest_base = MAX_PRIORITY - max(PRIORITY_OFFSETS.values())
    if not 1 <= base <= highest_base:
        raise ValueError(f"realtime priority base must be 0 (off) or 1..{highest_base}, got {base}")
    return {name: base + offset for name, offset in PRIORITY_OFFSETS.items()}


def set_process_priority(priority: int) -> int:
    """Put every thread of this process under SCHED_FIFO at ``priority``.

    Threads started later inherit it from the thread that starts them. Returns
    the number of threads changed (0 for ``priority`` 0, which changes nothing).

    Raises
    ------
    PermissionError
        When the process may not use real-time scheduling, with what it needs.
    ValueError
        For a priority outside 0..MAX_PRIORITY.
    """
    if not 0 <= priority <= MAX_PRIORITY:
        raise ValueError(f"realtime_priority must be in 0..{MAX_PRIORITY}, got {priority}")
    if priority == 0:
        return 0
    threads = [int(tid) for tid in os.listdir("/proc/self/task")]
    for tid in threads:
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
        except PermissionError as error:
            raise PermissionError(f"SCHED_FIFO priority {priority} refused ({error.strerror}): the process needs "
                                  "CAP_SYS_NICE or an rtprio limit of at least that (ulimit -r, "
                                  "/etc/security/limits.d); set realtime_priority to 0 to run without") from error
        except ProcessLookupError:  # this thread ended meanwhile; the others still get it
            continue
    return len(threads)
