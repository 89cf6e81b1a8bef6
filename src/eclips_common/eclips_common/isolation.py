"""Keep each run on its own ROS domain, reachable from this machine only.

A run (the loop supervisor, or one test session) takes a domain id no other live
run on this machine holds: it locks ``<tmp>/eclips-domains/<id>.lock`` with
``flock`` for its lifetime, so the lock vanishes with the process even on SIGKILL.

Its processes use the project's Fast DDS profile (``config/fastdds_loop.xml`` of
eclips_common: a 2 s participant lease, a 10 ms writer heartbeat; the file says why).
"""
from __future__ import annotations

import fcntl
import os
import random
import tempfile
from pathlib import Path

from ament_index_python.packages import get_package_share_directory

# Fast DDS derives ports from the domain id; 1..101 stays clear of the default
# domain 0 and of the ephemeral port range on Linux.
DOMAIN_IDS = range(1, 102)
_held = []

#: The Fast DDS profile every run uses (why each setting: the file's comments).
PROFILE_FILENAME = "fastdds_loop.xml"


def fastdds_profile() -> str:
    """Path of the installed Fast DDS profile of the loop (``share/eclips_common/config``)."""
    return os.path.join(get_package_share_directory("eclips_common"), "config", PROFILE_FILENAME)


def _lock_dir() -> Path:
    path = Path(tempfile.gettempdir()) / "eclips-domains"
    path.mkdir(exist_ok=True)
    return path


def allocate_domain_id(seed: int | None = None) -> int:
    """Lock and return a free ROS domain id, held until this process exits.

    Raises
    ------
    RuntimeError
        If every id in :data:`DOMAIN_IDS` is held by another run.
    """
    lock_dir = _lock_dir()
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
    """Environment for child processes: localhost-only discovery on ``domain_id``, the loop's Fast DDS profile.

    A Fast DDS profile file the caller's environment already names is kept.
    """
    env = dict(os.environ if base is None else base)
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    if not env.get("FASTRTPS_DEFAULT_PROFILES_FILE") and not env.get("FASTDDS_DEFAULT_PROFILES_FILE"):
        env["FASTRTPS_DEFAULT_PROFILES_FILE"] = fastdds_profile()
    return env


def node_pids(domain_id: int) -> dict[str, int]:
    """PIDs of the node processes running on ``domain_id``, by node name.

    A node process names its node with a ``__node:=`` remap; a process of several
    composed nodes (``loop_container``) names them after ``--nodes``.
    """
    pids = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            arguments = (entry / "cmdline").read_bytes().split(b"\0")
            environ = (entry / "environ").read_bytes().split(b"\0")
        except OSError:  # gone, or not ours to read
            continue
        if f"ROS_DOMAIN_ID={domain_id}".encode() not in environ:
            continue
        for i, argument in enumerate(arguments):
            if argument.startswith(b"__node:="):
                pids[argument[len(b"__node:="):].decode()] = int(entry.name)
            elif argument == b"--nodes" and i + 1 < len(arguments):
                pids.update((name, int(entry.name)) for name in arguments[i + 1].decode().split(",") if name)
    return pids
