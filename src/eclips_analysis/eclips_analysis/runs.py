"""Reading a run bag: its modal series, loop events, RTC statuses, ``custom_data`` and attachments.

The modal time series of the true residual (the ground-truth residual projected
on the control basis), of the open-loop disturbance and of the RTC's estimate
come from the RTC's ``DmCommand``, which carries them for the WFS frame each
command answers (``true_residual_m``, ``true_disturbance_m``, ``estimate_m``;
bags recorded before: ``ModalVector`` with quantity TRUE_RESIDUAL, DISTURBANCE,
RECONSTRUCTED_RESIDUAL). Missing frames are left as they are (see
:mod:`eclips_analysis.spectra`).

The bag is the whole record: the basis, WFS calibration and controllers of the
run are read from its MCAP attachments (:func:`run_inputs`), its parameters from
its ``custom_data``; a bag moved to another machine gives the same report. Bags
recorded before attachments fall back on the files their parameter file names.

Series are found by message type (and ``quantity``), not by topic name, so bags
written by ``ros2 bag record`` with remapped topics work as long as they carry
eclips_msgs types. Every MCAP file is read through and its CRCs verified first
(:func:`eclips_analysis.recovery.check_mcap`): a bag with a damaged chunk is
refused with the file and the chunk's byte offset, never analysed in part. An
unfinished bag (writer killed: no ``metadata.yaml``; or an MCAP cut short or
with a damaged summary) is rebuilt from its complete chunks with
:func:`eclips_analysis.recovery.recover_bag` into a temporary folder (or
``recovered_dir``), never into the bag itself, and that copy is read.
"""
from __future__ import annotations

import io
import tempfile
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
import yaml
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.rosbag2 import ReaderError
from rosbags.typesys import Stores, get_typestore
from tqdm import tqdm

from eclips_common.param_file import ParameterFile, ParameterFileError, parse_parameter_file

from .loop_events import LoopEvent
from .provenance import (ATTACHMENT_BASIS, ATTACHMENT_CALIBRATION, ATTACHMENT_CONTROLLERS, KEY_CONFIG_YAML,
                         named_inputs)
from .recording import METADATA_FILENAME
from .recovery import RecoveryReport, check_mcap, read_attachments, recover_bag

DM_COMMAND = "eclips_msgs/msg/DmCommand"
MODAL_VECTOR = "eclips_msgs/msg/ModalVector"
LOOP_EVENT = "eclips_msgs/msg/LoopEvent"
LOOP_STATUS = "eclips_msgs/msg/LoopStatus"
#: RTC state of an opened loop (eclips_rtc.safety.OPEN_LOOP): the data after it are not a closed loop's.
OPEN_LOOP = "open_loop"
#: Roles of the series, by the ModalVector constant naming their quantity.
ROLES = {"residual": "TRUE_RESIDUAL", "disturbance": "DISTURBANCE",
         "reconstructed": "RECONSTRUCTED_RESIDUAL", "pseudo_open_loop": "PSEUDO_OPEN_LOOP"}
#: The same roles in a DmCommand, by field. Its command (values_m) is not analysed:
#: the report compares the residual with the disturbance and the estimate with the truth.
DM_COMMAND_FIELDS = {"residual": "true_residual_m", "disturbance": "true_disturbance_m",
                     "reconstructed": "estimate_m", "pseudo_open_loop": "pseudo_open_loop_m"}


class NotAnEclipsRun(ValueError):
    """A bag the analysis cannot use, with what is missing."""


@dataclass
class ModalRecord:
    """One modal series as recorded, in frame order.

    Attributes
    ----------
    topic, quantity, basis_id : str
        ``quantity``: the ModalVector quantity, or the DmCommand field it came from.
    frame_index : ndarray of int, shape (T,)
        WFS frame (``DmCommand.answers_frame_index``, ``ModalVector.frame_index``).
    time_s : ndarray, shape (T,)
        The frame's exposure end (DmCommand) or header stamp (ModalVector), in
        simulated or wall-clock time.
    coefficients_m : ndarray, shape (T, K)
    bag_time_ns : ndarray of int, shape (T,)
        Receive times stored in the bag (the time base of the loop events).
    """

    topic: str
    quantity: str
    basis_id: str
    frame_index: np.ndarray
    time_s: np.ndarray
    coefficients_m: np.ndarray
    bag_time_ns: np.ndarray


@dataclass
class RunData:
    """What :func:`load_run` reads from one bag."""

    path: Path
    name: str
    custom_data: dict
    records: dict[str, ModalRecord]
    events: list[LoopEvent] = field(default_factory=list)
    #: What the RTC's statuses in the bag say: ``opened`` (message and ``stamp_ns`` of its first
    #: ``open_loop`` status, or None), ``frames_skipped`` (its last count; 0 in older bags).
    rtc: dict = field(default_factory=lambda: {"opened": None, "frames_skipped": 0})
    recovery: RecoveryReport | None = None
    recovery_reason: str = ""
    #: The bag's MCAP attachments by name (``eclips_analysis.provenance.RUN_ATTACHMENTS``).
    attachments: dict[str, bytes] = field(default_factory=dict)

    @cached_property
    def config(self) -> ParameterFile | None:
        """The run's parameter file as stored in the bag, or None if the bag holds none.

        Raises
        ------
        NotAnEclipsRun
            A stored parameter file that is not one.
        """
        text = self.custom_data.get(KEY_CONFIG_YAML, "")
        try:
            return parse_parameter_file(text, f"{self.name}: stored parameter file") if text else None
        except ParameterFileError as error:
            raise NotAnEclipsRun(str(error)) from None


def _modal_vector_series(msg, roles_by_quantity: dict):
    """``(role, quantity, frame, time_s, values)`` of a ModalVector (unknown quantities as their role)."""
    yield (roles_by_quantity.get(msg.quantity, msg.quantity), msg.quantity, msg.frame_index,
           msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec, msg.coefficients_m)


def _dm_command_series(msg, answered: set):
    """The series a DmCommand carries for the WFS frame it answers, the first time it answers it.

    A loop command carries its frame's record; so does the flat safe-state command
    that answers each frame once the loop is open. The watchdog's safe-state
    commands carry none, and repeat the frame they hold.
    """
    if msg.answers_frame_index in answered or not len(msg.true_residual_m):
        return
    answered.add(msg.answers_frame_index)
    for role, name in DM_COMMAND_FIELDS.items():
        values = getattr(msg, name, ())  # bags recorded before pseudo_open_loop_m existed lack it
        if len(values):
            yield role, name, msg.answers_frame_index, msg.exposure_end_s, values


def _collect(reader, connections, series, context, progress: bool, name: str) -> dict[str, dict]:
    """Rows of every series in ``connections``, by role: ``series(msg, context)`` says which."""
    raw = {}
    total = sum(c.msgcount for c in connections)
    for connection, bag_time_ns, data in tqdm(reader.messages(connections=connections), total=total,
                                              unit="msg", disable=not progress, desc=name):
        msg = reader.deserialize(data, connection.msgtype)
        for role, quantity, frame, time_s, values in series(msg, context):
            entry = raw.setdefault(role, {"topic": connection.topic, "quantity": quantity,
                                          "basis_id": msg.basis_id, "rows": []})
            entry["rows"].append((frame, time_s, bag_time_ns, np.array(values, dtype=float)))
    return raw


def read_metadata(path: Path) -> dict:
    """``rosbag2_bagfile_information`` of a bag's ``metadata.yaml``.

    Raises
    ------
    NotAnEclipsRun
        Not YAML, or not the rosbag2 layout (the message names the file and the fault).
    """
    file = path / METADATA_FILENAME
    try:
        document = yaml.safe_load(file.read_text("utf8"))
    except yaml.YAMLError as error:
        mark = getattr(error, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise NotAnEclipsRun(f"{file}: not valid YAML{where}: "
                             f"{getattr(error, 'problem', None) or error}") from None
    except UnicodeDecodeError as error:
        raise NotAnEclipsRun(f"{file}: not UTF-8 text ({error.reason} at byte {error.start})") from None
    info = document.get("rosbag2_bagfile_information") if isinstance(document, dict) else None
    if not isinstance(info, dict) or not isinstance(info.get("relative_file_paths"), list):
        raise NotAnEclipsRun(f"{file}: not a rosbag2 metadata file (no rosbag2_bagfile_information "
                             "with relative_file_paths)")
    return info


def _why_recover(path: Path) -> str:
    """Why the bag must be rebuilt before reading, or ``""`` when it is finished and whole.

    Every MCAP file is read through and its CRCs checked (`check_mcap`).

    Raises
    ------
    NotAnEclipsRun
        Not a bag folder, a bad ``metadata.yaml``, a listed file missing.
    CorruptBagError
        A damaged MCAP file (named, with the offset of the damage).
    """
    if not path.is_dir():
        raise NotAnEclipsRun(f"{path}: not a rosbag2 bag directory ("
                             + ("a file: give the folder that holds it)" if path.exists()
                                else "no such directory)"))
    if not (path / METADATA_FILENAME).is_file():
        if not any(path.glob("*.mcap")):
            raise NotAnEclipsRun(f"{path}: no {METADATA_FILENAME} and no .mcap file")
        return f"no {METADATA_FILENAME} (the writer did not finish)"
    for name in read_metadata(path)["relative_file_paths"]:
        file = path / str(name)
        if not file.is_file():
            raise NotAnEclipsRun(f"{path / METADATA_FILENAME} lists {name}, which is missing")
        if file.suffix == ".mcap":
            check = check_mcap(file)
            if check.unfinished:
                return f"{file}: {check.unfinished}"
    return ""


def load_run(path: str | Path, *, recover: bool = True, recovered_dir: str | Path | None = None,
             progress: bool = False) -> RunData:
    """Read the modal series of one run bag.

    The series come from the RTC's ``DmCommand`` messages (estimate and ground
    truth of the frame each answers) or, in bags recorded before those carried
    them, from ``ModalVector`` messages. Every MCAP file is verified first
    (`check_mcap`): a damaged chunk is refused, never read. A bag that is
    unfinished (no ``metadata.yaml``, or an MCAP cut short or with a damaged
    summary) is rebuilt by `recover_bag` from its complete chunks, into another
    folder: the bag itself is never written to.

    Parameters
    ----------
    path : path
        rosbag2 bag directory (MCAP or sqlite3).
    recover : bool
        Rebuild an unfinished bag first (else refuse it).
    recovered_dir : path, optional
        Folder to keep the rebuilt bag in (as ``<recovered_dir>/<bag name>``);
        by default it goes to a temporary folder, removed once read.
    progress : bool
        tqdm bar over the messages.

    Raises
    ------
    NotAnEclipsRun
        Not a bag, an unreadable bag, or no series with a true residual; the
        message names what is missing and what the bag holds.
    CorruptBagError
        A damaged MCAP file: the message names the file and the byte offset.
    RecoveryError
        An unfinished bag with nothing to rebuild.
    """
    path = Path(path)
    reason = _why_recover(path)
    if not reason:
        return _read_run(path, path, progress)
    if not recover:
        raise NotAnEclipsRun(f"{path}: unfinished bag: {reason} (recovery disabled)")
    if recovered_dir is not None:
        return _recover_and_read(path, Path(recovered_dir) / path.name, reason, progress)
    with tempfile.TemporaryDirectory(prefix="eclips-recovered-") as folder:
        return _recover_and_read(path, Path(folder) / path.name, reason, progress)


def _recover_and_read(path: Path, output: Path, reason: str, progress: bool) -> RunData:
    try:
        recovery = recover_bag(path, output, progress=progress)
    except OSError as error:
        raise NotAnEclipsRun(f"{path}: unfinished bag ({reason}); its recovered copy cannot be written to "
                             f"{output}: {error.strerror or error} (name another folder with "
                             "--recovered-dir)") from None
    return _read_run(path, output, progress, recovery=recovery, recovery_reason=reason)


def _read_run(path: Path, bag: Path, progress: bool, recovery: RecoveryReport | None = None,
              recovery_reason: str = "") -> RunData:
    """The series of ``bag`` (the run at ``path``, or its recovered copy)."""
    try:
        with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
            found = sorted({f"{c.topic} [{c.msgtype}]" for c in reader.connections})
            commands = [c for c in reader.connections if c.msgtype == DM_COMMAND]
            modal = [c for c in reader.connections if c.msgtype == MODAL_VECTOR]
            raw = {}
            if commands:
                raw = _collect(reader, commands, _dm_command_series, set(), progress, path.name)
            if "residual" not in raw and modal:
                constants = reader.typestore.types[MODAL_VECTOR]
                # A bag's own ModalVector definition may predate a quantity (PSEUDO_OPEN_LOOP).
                roles = {getattr(constants, const): role for role, const in ROLES.items()
                         if hasattr(constants, const)}
                raw = _collect(reader, modal, _modal_vector_series, roles, progress, path.name)
            event_connections = [c for c in reader.connections if c.msgtype == LOOP_EVENT]
            events = []
            if event_connections:  # no connections at all would mean all of them to rosbags
                events = sorted((LoopEvent.from_msg(reader.deserialize(data, LOOP_EVENT))
                                 for _, _, data in reader.messages(connections=event_connections)),
                                key=lambda e: e.stamp_ns)
            rtc = _rtc_statuses(reader)
    except (AnyReaderError, ReaderError) as error:
        raise NotAnEclipsRun(f"{bag}: rosbags cannot read the bag: {error}") from None
    if not commands and not modal:
        raise NotAnEclipsRun(f"{path}: cannot analyse: no {DM_COMMAND} topic and no {MODAL_VECTOR} topic "
                             f"(the bag holds: {', '.join(found) or 'nothing'})")
    if "residual" not in raw:
        quantities = sorted({entry["quantity"] for entry in raw.values()})
        raise NotAnEclipsRun(
            f"{path}: cannot analyse: no true residual: no {DM_COMMAND} with "
            f"true_residual_m, no {MODAL_VECTOR} with quantity TRUE_RESIDUAL; series found: "
            f"{quantities or 'none'} on {', '.join(c.topic for c in commands + modal)}")
    # rosbags' unified Reader does not expose custom_data; metadata.yaml is rosbag2's documented format.
    custom_data = dict(read_metadata(bag).get("custom_data") or {})
    records = {}
    for role in ROLES:
        if role not in raw:
            continue
        entry = raw[role]
        rows = sorted(entry["rows"], key=lambda r: r[0])
        sizes = {r[3].size for r in rows}
        if len(sizes) != 1:
            raise NotAnEclipsRun(f"{path}: {entry['topic']} changes its number of modes ({sorted(sizes)})")
        records[role] = ModalRecord(
            topic=entry["topic"], quantity=entry["quantity"], basis_id=entry["basis_id"],
            frame_index=np.array([r[0] for r in rows], dtype=np.int64),
            time_s=np.array([r[1] for r in rows]), bag_time_ns=np.array([r[2] for r in rows], dtype=np.int64),
            coefficients_m=np.stack([r[3] for r in rows]))
    return RunData(path=path, name=path.name, custom_data=custom_data, records=records,
                   events=events, rtc=rtc, recovery=recovery, recovery_reason=recovery_reason,
                   attachments=read_attachments(bag))


def _rtc_statuses(reader) -> dict:
    """The RTC's first ``open_loop`` status and its last count of skipped frames (see :class:`RunData`)."""
    rtc = {"opened": None, "frames_skipped": 0}
    connections = [c for c in reader.connections if c.msgtype == LOOP_STATUS]
    if not connections:  # no connections at all would mean all of them to rosbags
        return rtc
    for _, stamp_ns, data in reader.messages(connections=connections):
        status = reader.deserialize(data, LOOP_STATUS)
        if status.node_name != "rtc":
            continue
        # Bags from before the field have none.
        rtc["frames_skipped"] = int(getattr(status, "frames_skipped", 0))
        if status.state == OPEN_LOOP and rtc["opened"] is None:
            rtc["opened"] = {"message": status.message, "stamp_ns": int(stamp_ns)}
    return rtc


#: The inputs of a run's prediction and contrast model, by role, and their attachments.
_INPUT_ROLES = {"basis": ATTACHMENT_BASIS, "calibration": ATTACHMENT_CALIBRATION, "controllers": ATTACHMENT_CONTROLLERS}


def run_inputs(run: RunData) -> dict:
    """The files a run was made from, as its bag carries them, and where they came from.

    Returns a dict with ``basis`` (a path or a file object, or None),
    ``calibration`` and ``controllers`` (likewise) and ``source``: ``"bag"`` when
    the bag holds them as attachments; ``"files"`` for a bag recorded before
    attachments, whose parameter file names them (used only if they are still
    there); ``None`` for neither.
    """
    attached = run.attachments
    if ATTACHMENT_BASIS in attached:
        return dict({role: io.BytesIO(attached[name]) if name in attached else None
                     for role, name in _INPUT_ROLES.items()}, source="bag")
    named = named_inputs(run.config or ParameterFile({}))
    paths = {role: Path(named[name][1]) if name in named else None for role, name in _INPUT_ROLES.items()}
    inputs = {role: path if path is not None and path.is_file() else None for role, path in paths.items()}
    return dict(inputs, source="files" if any(inputs.values()) else None)
