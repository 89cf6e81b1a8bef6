"""rosbag2 (MCAP) bags of telescope OPD frames.

A bag is a rosbag2 directory as ROS 2 Jazzy writes it: ``metadata.yaml``
(version 9) and one ``.mcap`` file (profile ``ros2``, zstd chunk compression,
message definitions embedded), with ``eclips_msgs/msg/OpdFrame`` messages on
``/telescope/opd`` stamped at the series rate from ``start_time_ns``. The PCA
basis of the series is stored beside them as ``basis.npz`` (rosbag2 readers
only open the files that ``metadata.yaml`` lists, so it does not disturb them).

Writing goes to a hidden temporary directory next to the target, renamed into
place only once complete: an error never leaves a partial bag behind.
"""
from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness,
                                QosReliability, QosTime)
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.rosbag2.enums import CompressionFormat, CompressionMode
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore
from tqdm import tqdm

from .pca import PcaBasis
from .synthetic import ModalSeries

OPD_TOPIC = "/telescope/opd"
OPD_MSGTYPE = "eclips_msgs/msg/OpdFrame"
BASIS_FILENAME = "basis.npz"
MSGS_DIR_ENV = "ECLIPS_MSGS_DIR"
FRAME_ID = "telescope_pupil"
_CHUNK_FRAMES = 256
# rosbag2's encoding of an unset (infinite) QoS duration.
_INFINITE = QosTime(sec=9223372036, nsec=854775807)
OPD_QOS = Qos(history=QosHistory.KEEP_LAST, depth=10, reliability=QosReliability.RELIABLE,
              durability=QosDurability.VOLATILE, deadline=_INFINITE, lifespan=_INFINITE,
              liveliness=QosLiveliness.AUTOMATIC, liveliness_lease_duration=_INFINITE,
              avoid_ros_namespace_conventions=False)


def find_msg_dir(msg_dir: str | Path | None = None) -> Path:
    """Folder of the ``eclips_msgs`` ``.msg`` files.

    Looks, in order, at ``msg_dir``, the ``ECLIPS_MSGS_DIR`` environment
    variable, then the installed package through the ament index.

    Raises
    ------
    FileNotFoundError
        When none of them holds ``OpdFrame.msg``.
    """
    if msg_dir is None:
        msg_dir = os.environ.get(MSGS_DIR_ENV)
    if msg_dir is None:
        # Here, not at the top: with msg_dir or the variable, no ament index is needed.
        from eclips_common.share import share_path
        try:
            msg_dir = share_path("eclips_msgs", "msg")
        except FileNotFoundError as error:
            raise FileNotFoundError(f"{error}; or give msg_dir or ${MSGS_DIR_ENV}") from error
    msg_dir = Path(msg_dir)
    if not (msg_dir / "OpdFrame.msg").is_file():
        raise FileNotFoundError(f"msg_dir {msg_dir} holds no OpdFrame.msg")
    return msg_dir


def make_typestore(msg_dir: str | Path | None = None,
                   msg_names: tuple[str, ...] = ("OpdFrame",)) -> Typestore:
    """Jazzy typestore (std_msgs included) with ``eclips_msgs`` types registered
    from their .msg text.

    Parameters
    ----------
    msg_dir : path, optional
        See `find_msg_dir`.
    msg_names : tuple of str
        Which ``eclips_msgs`` messages to register (only what the bag holds:
        rosbags 0.11 cannot parse every valid .msg, e.g. string constants
        followed by a comment).
    """
    folder = find_msg_dir(msg_dir)
    typestore = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for name in msg_names:
        types.update(get_types_from_msg((folder / f"{name}.msg").read_text(), f"eclips_msgs/msg/{name}"))
    typestore.register(types)
    return typestore


def write_opd_bag(path: str | Path, series: ModalSeries | np.ndarray, *,
                  rate_hz: float | None = None, pixel_scale_m: float | None = None,
                  pupil_id: str | None = None, basis: PcaBasis | None = None,
                  start_time_ns: int = 0, msg_dir: str | Path | None = None,
                  progress: bool = False) -> Path:
    """Write an OPD series as a rosbag2 MCAP bag directory.

    Parameters
    ----------
    path : path
        Bag directory to create; must not exist.
    series : ModalSeries or ndarray, shape (T, n, n)
        The frames [m]. A `ModalSeries` is synthesised chunk by chunk.
    rate_hz, pixel_scale_m, pupil_id : optional
        Required for an array; default to the `ModalSeries`' own.
    basis : PcaBasis, optional
        Stored as ``basis.npz``; its ``basis_id`` goes into every message.
    start_time_ns : int
        Stamp of frame 0; frame k is stamped ``start_time_ns + k / rate_hz``.
    msg_dir : path, optional
        Where the .msg files are (see `find_msg_dir`).
    progress : bool
        Show a tqdm progress bar.

    Returns
    -------
    Path
        The bag directory.
    """
    path = Path(path)
    if isinstance(series, ModalSeries):
        rate_hz = series.rate_hz if rate_hz is None else rate_hz
        pixel_scale_m = series.pupil.pixel_scale_m if pixel_scale_m is None else pixel_scale_m
        pupil_id = series.pupil.pupil_id if pupil_id is None else pupil_id
        num_frames, grid_px = series.num_frames, series.modes_m.shape[-1]
    else:
        if series.ndim != 3 or series.shape[1] != series.shape[2]:
            raise ValueError(f"series must be a (T, n, n) cube, got shape {series.shape}")
        if rate_hz is None or pixel_scale_m is None or pupil_id is None:
            raise ValueError("rate_hz, pixel_scale_m and pupil_id are required for an array series")
        num_frames, grid_px = series.shape[0], series.shape[1]
    if not rate_hz > 0:
        raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
    if path.exists():
        raise FileExistsError(f"bag path {path} exists already")
    typestore = make_typestore(msg_dir)
    opd_frame = typestore.types[OPD_MSGTYPE]
    header = typestore.types["std_msgs/msg/Header"]
    stamp = typestore.types["builtin_interfaces/msg/Time"]
    basis_id = basis.basis_id if basis is not None else ""

    path.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    try:
        bag_dir = staging / path.name
        writer = Writer(bag_dir, version=9, storage_plugin=StoragePlugin.MCAP)
        # STORAGE mode is MCAP chunk compression (zstd), as rosbag2 does it.
        writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        with writer:
            connection = writer.add_connection(OPD_TOPIC, OPD_MSGTYPE, typestore=typestore,
                                               offered_qos_profiles=[OPD_QOS])
            bar = tqdm(total=num_frames, unit="frame", disable=not progress, desc=path.name)
            for start in range(0, num_frames, _CHUNK_FRAMES):
                stop = min(start + _CHUNK_FRAMES, num_frames)
                chunk = (series.opd_frames_m(start, stop) if isinstance(series, ModalSeries)
                         else series[start:stop])
                for k, frame in zip(range(start, stop), chunk):
                    if frame.shape != (grid_px, grid_px):
                        raise ValueError(f"frame {k} has shape {frame.shape}, expected {(grid_px, grid_px)}")
                    t_ns = start_time_ns + round(k * 1e9 / rate_hz)
                    msg = opd_frame(
                        header=header(stamp=stamp(sec=t_ns // 10**9, nanosec=t_ns % 10**9),
                                      frame_id=FRAME_ID),
                        frame_index=k, grid_size_px=grid_px, pixel_scale_m=float(pixel_scale_m),
                        pupil_id=pupil_id, basis_id=basis_id, exposure_start_s=t_ns * 1e-9,
                        exposure_s=0.0,
                        opd_m=np.ascontiguousarray(frame, dtype=np.float64).ravel(),
                        basis_coefficients_m=np.zeros(0))
                    writer.write(connection, t_ns, typestore.serialize_cdr(msg, OPD_MSGTYPE))
                bar.update(stop - start)
            bar.close()
        if basis is not None:
            basis.save(bag_dir / BASIS_FILENAME)
        bag_dir.rename(path)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return path


def read_opd_frames(path: str | Path) -> Iterator[tuple[int, object]]:
    """Yield ``(timestamp_ns, OpdFrame message)`` in time order with rosbags.

    The bag's embedded definitions are used, so no .msg files are needed.
    ``msg.opd_m`` is a read-only numpy view.
    """
    with AnyReader([Path(path)], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        connections = [c for c in reader.connections if c.topic == OPD_TOPIC]
        if not connections:
            raise ValueError(f"bag {path} has no {OPD_TOPIC} topic")
        for connection, timestamp_ns, raw in reader.messages(connections=connections):
            yield timestamp_ns, reader.deserialize(raw, connection.msgtype)


def read_opd_cube(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """All frames of a bag: ``(timestamps_ns (T,), opd_m (T, n, n))``."""
    stamps, frames = [], []
    for timestamp_ns, msg in read_opd_frames(path):
        stamps.append(timestamp_ns)
        frames.append(np.asarray(msg.opd_m).reshape(msg.grid_size_px, msg.grid_size_px))
    return np.asarray(stamps, dtype=np.int64), np.stack(frames)


def load_basis(path: str | Path) -> PcaBasis | None:
    """The PCA basis stored with a bag, or None if it has none."""
    basis_path = Path(path) / BASIS_FILENAME
    return PcaBasis.load(basis_path) if basis_path.is_file() else None


def bag_message_count(path: str | Path) -> int:
    """Number of OPD frames a readable bag holds.

    Raises
    ------
    ValueError
        When the directory is not a readable bag with the OPD topic.
    """
    try:
        with AnyReader([Path(path)], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
            return sum(c.msgcount for c in reader.connections if c.topic == OPD_TOPIC)
    except Exception as error:  # rosbags raises several types for unreadable bags
        raise ValueError(f"{path} is not a readable OPD bag: {error}") from error
