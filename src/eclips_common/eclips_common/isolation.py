"""Keep each run on its own ROS domain, reachable from this machine only.

A run (the loop supervisor, or one test session) takes a domain id no other live
run on this machine holds: it locks ``<tmp>/eclips-domains/<id>.lock`` with
``flock`` for its lifetime, so the lock vanishes with the process even on SIGKILL.
"""
from __future__ import annotations

import fcntl
import os
import random
import tempfile
from pathlib import Path

# Fast DDS derives ports from the domain id; 1..101 stays clear of the default
# domain 0 and of the ephemeral port range on Linux.
DOMAIN_IDS = range(1, 102)
_held = []


def allocate_domain_id(seed: int | None = None) -> int:
    """Lock and return a free ROS domain id, held until this process exits.

    Raises
    ------
    RuntimeError
        If every id in :data:`DOMAIN_IDS` is held by another run.
    """
    lock_dir = Path(tempfile.gettempdir()) / "eclips-domains"
    lock_dir.mkdir(exist_ok=True)
    candidates = list(DOMAIN_IDS)
    random.Random(seed if seed is not None else os.getpid()).shuffle(candidates)
    for domain_id in candidates:
        handle = open(lock_dir / f"{domain_id}.lock", "w")
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.close()
            continue
        _held.append(handle)
        return domain_id
    raise RuntimeError(f"no free ROS domain id in {DOMAIN_IDS.start}..{DOMAIN_IDS.stop - 1}")


def isolated_environment(domain_id: int, base: dict | None = None) -> dict:
    """Environment for child processes: localhost-only discovery on ``domain_id``."""
    env = dict(os.environ if base is None else base)
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    return env
