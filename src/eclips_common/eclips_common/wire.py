"""The loop's hot path on the wire: messages encoded to CDR bytes and decoded from them directly.

rclpy converts a message object to its C struct and back on every publish and
take; for the loop's messages that costs more than the transport itself once
the nodes share a process (Fast DDS intra-process delivery: ~20 us a message
with raw bytes against ~45-60 us with message objects, 4096 doubles, measured
on these machines). So the loop publishes bytes it encodes itself
(``Publisher.publish(bytes)``), takes raw bytes (``raw=True`` subscriptions)
and decodes them with :class:`WireCodec`, whose arrays are zero-copy views of
the received buffer.

The encoding is CDR (XCDR1, little endian), as rmw_fastrtps writes it: a 4-byte
encapsulation header, every primitive aligned to its size counted from the end
of that header, strings as a uint32 length (with the terminating NUL) and the
bytes, sequences as a uint32 count and the elements. The test suite checks the
bytes against ``rclpy.serialization.serialize_message`` for every loop type.

A reader in the publisher's own process (:mod:`.intra`) is handed the field
values themselves, as :meth:`WireCodec.normalize` makes them: what decoding the
bytes would give (every field, each number as the CDR round trip leaves it,
arrays as read-only copies, or shared where no one can write them), without encoding or decoding. The bytes are made
only for a reader in another process (DDS) or a record topic, from those same
values. ``tests/test_messages.py`` holds ``normalize`` to ``decode(encode())``
for every loop type, and ``tests/test_deployments.py`` the bags of the two ways.

Field names are flattened: the top-level ``header`` gives ``stamp_sec``,
``stamp_nanosec`` and ``frame_id``; other nested fields join their path with
``_``.
"""
from __future__ import annotations

import importlib
import struct
import time

import numpy as np
from rclpy.duration import Duration

from . import intra
from .msgconv import stamp_from_seconds

_ENCAPSULATION = b"\x00\x01\x00\x00"
_U32 = struct.Struct("<I")
_PRIMITIVES = {
    "boolean": "?", "octet": "B", "uint8": "B", "int8": "b", "char": "B", "uint16": "H", "int16": "h",
    "uint32": "I", "int32": "i", "uint64": "Q", "int64": "q", "float": "f", "double": "d",
}
_SEQUENCES = {"sequence<double>": np.dtype("<f8"), "sequence<float>": np.dtype("<f4")}
_PRIMITIVE, _STRING, _SEQUENCE = range(3)


def _message_class(type_name: str):
    package, name = type_name.split("/")
    return getattr(importlib.import_module(f"{package}.msg"), name)


def _flatten(msg_type, prefix: str = "") -> list[tuple[str, str]]:
    fields = []
    for name, kind in msg_type.get_fields_and_field_types().items():
        if kind in _PRIMITIVES or kind == "string" or kind in _SEQUENCES:
            fields.append((prefix + name, kind))
        elif "/" in kind:
            nested_prefix = "" if (not prefix and name == "header") else f"{prefix}{name}_"
            fields.extend(_flatten(_message_class(kind), nested_prefix))
        else:
            raise TypeError(f"{msg_type.__name__}.{name}: field type {kind} is not supported on the wire")
    return fields


def _unchanged_by_round_trip(kind: str) -> tuple[type | None, int | None, int | None]:
    """(type, lowest, highest) of the values of a field of ``kind`` that CDR leaves as they are."""
    if kind == "double":
        return float, None, None
    if kind == "boolean":
        return bool, None, None
    if kind in _PRIMITIVES and kind != "float":
        bits = 8 * struct.calcsize(_PRIMITIVES[kind])
        signed = _PRIMITIVES[kind].islower()
        return int, -(1 << (bits - 1)) if signed else 0, (1 << (bits - 1 if signed else bits)) - 1
    return None, None, None     # float32 rounds, strings and sequences have their own path


def _frozen(array: np.ndarray) -> bool:
    """Whether no one can write ``array``'s values: it and the array or bytes owning its memory are read-only."""
    owner = array.base
    return not array.flags.writeable and (
        owner is None or type(owner) is bytes
        or (type(owner) is np.ndarray and not owner.flags.writeable and owner.base is None))


class WireCodec:
    """CDR encoder and decoder of one message type.

    Parameters
    ----------
    msg_type : type
        A generated ROS message class (e.g. ``eclips_msgs.msg.WfsFrame``); its
        fields may be primitives, strings, sequences of float64/float32 and
        nested messages of those.

    Examples
    --------
    >>> codec = WireCodec(WfsFrame)                                  # doctest: +SKIP
    >>> data = codec.encode({"frame_index": 3, "image_e": image})    # doctest: +SKIP
    >>> codec.decode(data)["image_e"]                                # doctest: +SKIP
    """

    def __init__(self, msg_type):
        self.msg_type = msg_type
        self.fields = _flatten(msg_type)
        names = [name for name, _ in self.fields]
        if len(set(names)) != len(names):
            raise TypeError(f"{msg_type.__name__}: flattened field names collide: {names}")
        self._plan = []
        for name, kind in self.fields:
            if kind in _PRIMITIVES:
                packer = struct.Struct("<" + _PRIMITIVES[kind])
                default = False if kind == "boolean" else (0.0 if kind in ("float", "double") else 0)
                self._plan.append((_PRIMITIVE, name, packer, packer.size, default))
            elif kind == "string":
                self._plan.append((_STRING, name, None, 4, ""))
            else:
                dtype = _SEQUENCES[kind]
                # The count is a uint32 (aligned to 4); the elements align to their own size.
                self._plan.append((_SEQUENCE, name, dtype, 4, None))
        self._names = frozenset(names)
        # normalize's shortcut for each field: the Python type (and range) a value of which
        # the CDR round trip leaves as it is.
        self._unchanged = [_unchanged_by_round_trip(kind) for _, kind in self.fields]

    def encode(self, values: dict) -> bytes:
        """CDR bytes of a message whose fields are ``values`` (missing ones: zero, '' or empty).

        Raises
        ------
        ValueError
            If a value does not fit its field (unknown name, wrong type or range).
        """
        self._refuse_unknown(values)
        parts = [_ENCAPSULATION]
        offset = 0  # counted from the end of the encapsulation header, as CDR aligns
        for kind, name, packer, align, default in self._plan:
            value = values.get(name, default)
            if kind == _PRIMITIVE:
                pad = -offset % align
                try:
                    parts.append(b"\0" * pad + packer.pack(value))
                except struct.error as exc:
                    raise ValueError(f"{self.msg_type.__name__}.{name} = {value!r}: {exc}") from exc
                offset += pad + align
            elif kind == _STRING:
                text = self._utf8(name, value)
                pad = -offset % 4
                parts.append(b"\0" * pad + _U32.pack(len(text) + 1) + text + b"\0")
                offset += pad + 4 + len(text) + 1
            else:
                array = self._array(name, value, packer)
                pad = -offset % 4
                parts.append(b"\0" * pad + _U32.pack(array.size))
                offset += pad + 4
                if array.size:
                    pad = -offset % packer.itemsize
                    if pad:
                        parts.append(b"\0" * pad)
                    parts.append(memoryview(array).cast("B"))
                    offset += pad + array.nbytes
        return b"".join(parts)

    def normalize(self, values: dict) -> dict:
        """The field values ``decode(encode(values))`` gives, without making the bytes.

        Numbers go through their CDR type (ranges checked, ``float`` fields
        rounded to float32), missing fields take their defaults, sequences
        become read-only contiguous arrays of their type that share no memory
        with ``values``, except an array read-only down to its memory's owner
        (no one can change it), which is taken as it is. ``encode`` of the
        result gives the bytes of ``values``.

        Raises
        ------
        ValueError
            Where ``encode`` would.
        """
        self._refuse_unknown(values)
        message = {}
        for (kind, name, spec, _, default), (same_type, low, high) in zip(self._plan, self._unchanged):
            value = values.get(name, default)
            if kind == _PRIMITIVE:
                if type(value) is same_type and (low is None or low <= value <= high):
                    message[name] = value
                    continue
                try:
                    message[name] = spec.unpack(spec.pack(value))[0]
                except struct.error as exc:
                    raise ValueError(f"{self.msg_type.__name__}.{name} = {value!r}: {exc}") from exc
            elif kind == _STRING:
                if not (type(value) is str and value.isascii()):
                    self._utf8(name, value)
                    value = str(value)   # a subclass of str decodes as str
                message[name] = value
            else:
                if type(value) is np.ndarray and value.dtype == spec:
                    # A C-order copy, unless no one can change the values (a fresh map its
                    # publisher froze): that one is shared, as CDR bytes would be.
                    array = value.reshape(-1) if value.flags.c_contiguous and _frozen(value) else value.flatten()
                else:
                    array = self._array(name, value, spec)
                    if isinstance(value, np.ndarray) and np.may_share_memory(array, value):
                        array = array.copy()
                array.flags.writeable = False
                message[name] = array
        return message

    def _refuse_unknown(self, values: dict) -> None:
        if not self._names.issuperset(values):
            raise ValueError(f"{self.msg_type.__name__}: no field(s) {sorted(set(values) - self._names)}")

    def _utf8(self, name: str, value) -> bytes:
        if not isinstance(value, str):
            raise ValueError(f"{self.msg_type.__name__}.{name} = {value!r}: a string field takes str")
        try:
            return value.encode("utf8")
        except UnicodeEncodeError as exc:
            raise ValueError(f"{self.msg_type.__name__}.{name}: {exc}") from exc

    def _array(self, name: str, value, dtype: np.dtype) -> np.ndarray:
        try:
            return np.ascontiguousarray(np.zeros(0) if value is None else value, dtype=dtype).reshape(-1)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{self.msg_type.__name__}.{name}: not a sequence of {dtype.name} ({exc})") from exc

    def decode(self, data) -> dict:
        """Field values of CDR bytes: numbers, strings, and read-only array views of ``data``.

        Raises
        ------
        ValueError
            If ``data`` is not a complete little-endian CDR message of this type.
        """
        name = self.msg_type.__name__
        if bytes(data[:4]) != _ENCAPSULATION:
            raise ValueError(f"{name}: not little-endian CDR (encapsulation {bytes(data[:4]).hex()})")
        view = memoryview(data)[4:]
        values = {}
        offset = 0
        try:
            for kind, field, packer, align, _ in self._plan:
                offset += -offset % align
                if kind == _PRIMITIVE:
                    values[field] = packer.unpack_from(view, offset)[0]
                    offset += align
                elif kind == _STRING:
                    (length,) = _U32.unpack_from(view, offset)
                    end = offset + 4 + length
                    if length < 1 or end > len(view):
                        raise ValueError(f"string {field} of {length} bytes runs past the message end")
                    values[field] = bytes(view[offset + 4:end - 1]).decode("utf8")
                    offset = end
                else:
                    (count,) = _U32.unpack_from(view, offset)
                    offset += 4
                    if count:
                        offset += -offset % packer.itemsize
                    if offset + count * packer.itemsize > len(view):
                        raise ValueError(f"sequence {field} of {count} values runs past the message end")
                    values[field] = np.frombuffer(view, dtype=packer, count=count, offset=offset)
                    offset += count * packer.itemsize
        except struct.error as exc:
            raise ValueError(f"{name}: truncated message ({len(view)} bytes): {exc}") from exc
        return values


def stamp_fields(time_s: float) -> dict:
    """``stamp_sec`` and ``stamp_nanosec`` of a header stamped ``time_s`` (msgconv.stamp_from_seconds)."""
    stamp = stamp_from_seconds(time_s)
    return {"stamp_sec": stamp.sec, "stamp_nanosec": stamp.nanosec}


class WirePublisher:
    """A publisher of the loop's messages: ``publish(values)`` hands them to every reader.

    Readers in the process (:mod:`.intra`) get the values as
    :meth:`WireCodec.normalize` makes them; readers in other processes get CDR
    bytes by DDS, encoded once. The same bytes can go to a second publisher of
    the same type (``publish(values, also=record_publisher)``), e.g. one frame
    in N to a recorder topic; with neither, no bytes are made.

    Parameters
    ----------
    node : rclpy.node.Node
    msg_type : type
        rclpy message class.
    topic : str
    qos : rclpy.qos.QoSProfile
    ack_window : int
        0: publish and go on. N > 0: after every N-th message, wait until every
        matched reader has acknowledged every message so far (DDS reliable
        acknowledgement). A reliable KEEP_LAST writer overwrites the oldest
        message of its history even when a reader has not acknowledged it yet, so
        with N at most the history depth a slow reader (the recorder of a lockstep
        run) slows the publisher down instead of losing messages.
    ack_timeout_s : float
        Longest such wait [s]; past it ``on_ack_timeout(message)`` is called and
        publishing goes on (what the reader then loses, it counts).
    on_ack_timeout : callable(str), optional

    Attributes
    ----------
    sent_at_s : float
        Wall time [s] the last message was handed to its transport. A reader in
        the process is called from ``publish``, so the time ``publish`` returns
        would include the readers' work: hop timings use this one.
    direct_readers_s : float
        Time [s] the last publish spent running its direct readers' callbacks
        (the frame's chain, when it was the outermost publish; a publish from
        inside a callback only queues them): not the publisher's own work.
    """

    def __init__(self, node, msg_type, topic: str, qos, ack_window: int = 0, ack_timeout_s: float = 5.0,
                 on_ack_timeout=None):
        if ack_window > qos.depth:
            raise ValueError(f"{topic}: ack_window {ack_window} exceeds the history depth {qos.depth}")
        self.codec = WireCodec(msg_type)
        self.topic = topic
        self.publisher = node.create_publisher(msg_type, topic, qos)
        self.bus = intra.current()
        if self.bus is not None:
            self.bus.advertise(topic)
        self.ack_window = ack_window
        self.ack_timeout = Duration(seconds=ack_timeout_s)
        self.on_ack_timeout = on_ack_timeout
        self.sent = 0
        self.sent_at_s = float("nan")
        self.direct_readers_s = 0.0

    def publish(self, values: dict, also: "WirePublisher | None" = None) -> None:
        """Send a message of fields ``values`` to this topic's readers, and its bytes to ``also`` if given.

        Raises
        ------
        ValueError
            If a value does not fit its field (:meth:`WireCodec.encode`); nothing is sent.
        """
        self.sent_at_s = time.time()
        if self.bus is None or not self.bus.readers(self.topic):
            data = self.codec.encode(values)
            self.publisher.publish(data)
        else:
            message = self.codec.normalize(values)
            delivering_s = time.perf_counter()
            self.bus.deliver(self.topic, message)
            self.direct_readers_s = time.perf_counter() - delivering_s
            # Readers delivered directly have no DDS subscription: any matched one is in another process.
            remote = self.publisher.get_subscription_count()
            data = self.codec.encode(message) if remote or also is not None else None
            if remote:
                self.publisher.publish(data)
        self._sent()
        if also is not None:
            also.publish_bytes(data)

    def publish_bytes(self, data: bytes) -> None:
        """Send CDR bytes of this topic's type by DDS (a record topic: no reader in the process)."""
        self.sent_at_s = time.time()
        if self.bus is not None and self.bus.readers(self.topic):
            raise RuntimeError(f"{self.topic}: read in this process; publish its values instead")
        self.publisher.publish(data)
        self._sent()

    def _sent(self) -> None:
        self.sent += 1
        if self.ack_window and self.sent % self.ack_window == 0 and \
                not self.publisher.wait_for_all_acked(self.ack_timeout) and self.on_ack_timeout is not None:
            self.on_ack_timeout(f"{self.topic}: a reader has not acknowledged messages up to {self.sent - 1} "
                                f"within {self.ack_timeout.nanoseconds / 1e9:g} s: publishing on, it may lose some")

    def get_subscription_count(self) -> int:
        """Matched readers: by DDS, and in this process directly."""
        direct = self.bus.readers(self.topic) if self.bus is not None else 0
        return self.publisher.get_subscription_count() + direct


def create_wire_subscription(node, msg_type, topic: str, callback, qos, on_error=None):
    """A raw subscription whose ``callback`` gets the decoded field dict of each message.

    A message that does not decode goes to ``on_error(message)`` (the node counts
    it rejected) instead of raising in the executor. In a process with an
    intra-process bus the callback may also be called directly by a publisher of
    the process (:mod:`.intra`), with the publisher's normalized values (a dict
    of its own: the reader may keep or change it).
    """
    codec = WireCodec(msg_type)

    def take(data: bytes) -> None:
        try:
            values = codec.decode(data)
        except ValueError as exc:
            if on_error is None:
                raise
            on_error(f"{topic}: {exc}")
            return
        callback(values)

    subscription = node.create_subscription(msg_type, topic, take, qos, raw=True)
    bus = intra.current()
    if bus is not None:
        bus.subscribe(topic, lambda message: callback(dict(message)), node, subscription)
    return subscription

