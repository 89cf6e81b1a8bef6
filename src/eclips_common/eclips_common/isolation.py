"""Keep each run on its own ROS domain, reachable from this machine only.

A run (the loop supervisor, or one test session) takes a domain id no other live
run on this machine holds: it locks ``<tmp>/eclips-domains/<id>.lock`` with
``flock`` for its lifetime, so the lock vanishes with the process even on SIGKILL.

Its processes also announce a 2 s DDS participant lease instead of Fast DDS's
20 s: a SIGKILLed node stays matched until its lease expires, and the reliable
publishers feeding it were seen to block for 3 s to over 40 s meanwhile (a
killed WFS stalled the telescope); with 2 s the loop and a restarted node go on
at once.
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

LEASE_PROFILE_XML = """<?xml version="1.0" encoding="UTF-8" ?>
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <participant profile_name="eclips_short_lease" is_default_profile="true">
      <rtps><builtin><discovery_config>
        <leaseDuration><sec>2</sec></leaseDuration>
        <leaseAnnouncement><nanosec>500000000</nanosec></leaseAnnouncement>
      </discovery_config></builtin></rtps>
    </participant>
  </profiles>
</dds>
"""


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
    """Environment for child processes: localhost-only discovery on ``domain_id``, short lease.

    A Fast DDS profile file the caller's environment already names is kept.
    """
    env = dict(os.environ if base is None else base)
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    if not env.get("FASTRTPS_DEFAULT_PROFILES_FILE") and not env.get("FASTDDS_DEFAULT_PROFILES_FILE"):
        profile = _lock_dir() / "fastdds_short_lease.xml"
        if not profile.exists() or profile.read_text() != LEASE_PROFILE_XML:
            tmp = profile.with_name(f"{profile.name}.{os.getpid()}")
            tmp.write_text(LEASE_PROFILE_XML)
            os.replace(tmp, profile)
        env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(profile)
    return env


def node_pids(domain_id: int) -> dict[str, int]:
    """PIDs of the node processes running on ``domain_id``, by node name (``__node:=`` remap)."""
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
        for argument in arguments:
            if argument.startswith(b"__node:="):
                pids[argument[len(b"__node:="):].decode()] = int(entry.name)
    return pids
