"""Every eclips_msgs type survives a round trip between two OS processes, and arrays are cheap."""
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from rclpy.node import Node

import eclips_msgs.msg as m
from eclips_common.msgconv import (from_float64_field, seconds_from_stamp, stamp_from_seconds,
                                   to_float64_field)
from eclips_common.qos import LOOP_QOS


def sample(msg_type):
    """A message of ``msg_type`` with every field set to a distinctive value."""
    rng = np.random.default_rng(7)
    values = {}
    for name, kind in msg_type.get_fields_and_field_types().items():
        if name == "header":
            values[name] = m.OpdFrame().header.__class__(stamp=stamp_from_seconds(12.345678901), frame_id="pupil")
        elif kind == "sequence<double>":
            values[name] = to_float64_field(rng.normal(size=64 * 64))
        elif kind == "double":
            values[name] = float(rng.normal())
        elif kind.startswith("uint"):
            values[name] = int(rng.integers(1, 200))
        elif kind == "string":
            values[name] = f"{name}-value"
        elif kind == "boolean":
            values[name] = True
        elif kind == "sequence<string>":
            values[name] = [f"{name}-{i}" for i in range(3)]
        elif kind == "sequence<uint64>":
            values[name] = [int(v) for v in rng.integers(1, 2**40, size=3)]
        else:
            raise AssertionError(f"untested field kind {kind} in {msg_type.__name__}")
    return msg_type(**values)


TYPES = [m.OpdFrame, m.WfsFrame, m.ModalVector, m.DmCommand, m.DmSurface, m.DmState, m.LoopStatus, m.LoopEvent]


@pytest.fixture
def echo_process():
    process = subprocess.Popen([sys.executable, str(Path(__file__).with_name("ros_echo.py"))],
                               stdout=subprocess.PIPE, text=True)
    assert process.stdout.readline().strip() == "ready"
    yield process
    process.send_signal(signal.SIGINT)
    # The helper's exit is not under test: on a loaded machine its DDS shutdown took over 10 s once.
    try:
        process.wait(30)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


def test_round_trip_between_processes(echo_process, ros_context, spin_until):
    node = Node("round_trip", context=ros_context)
    received = {}
    sent = {t: sample(t) for t in TYPES}
    publishers = {t: node.create_publisher(t, f"/echo/in/{t.__name__}", LOOP_QOS) for t in TYPES}
    for t in TYPES:
        node.create_subscription(t, f"/echo/out/{t.__name__}",
                                 lambda msg, t=t: received.setdefault(t, msg), LOOP_QOS)
    deadline = time.monotonic() + 30
    while len(received) < len(TYPES) and time.monotonic() < deadline:
        for t in set(TYPES) - set(received):
            publishers[t].publish(sent[t])
        spin_until([node], lambda: len(received) == len(TYPES), timeout_s=0.3)
    assert set(received) == set(TYPES), f"no echo for {set(TYPES) - set(received)}"
    for t in TYPES:
        assert received[t] == sent[t], t.__name__


def test_array_fields_convert_through_bytes():
    a = np.random.default_rng(0).normal(size=(128, 128))
    msg = m.OpdFrame(opd_m=to_float64_field(a))
    back = from_float64_field(msg.opd_m, (128, 128))
    np.testing.assert_array_equal(back, a)
    assert seconds_from_stamp(stamp_from_seconds(1.25)) == 1.25


@pytest.mark.parametrize("bad, problem", [(np.array([1.0, np.nan, 2.0, 3.0]), "NaN"),
                                          (np.ones(5), "expected 4 values")])
def test_bad_arrays_are_refused_with_a_clear_message(bad, problem):
    with pytest.raises(ValueError, match=problem):
        from_float64_field(to_float64_field(bad), (2, 2), name="opd_m")


# -- the hot path's own CDR (eclips_common.wire) --------------------------------
def _values_equal(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(
        np.array_equal(a[k], b[k]) if isinstance(a[k], np.ndarray) else a[k] == b[k] for k in a)


@pytest.mark.parametrize("msg_type", [t for t in TYPES if t is not m.LoopStatus])
def test_wire_codec_reads_what_rclpy_writes_and_writes_what_rclpy_reads(msg_type):
    from rclpy.serialization import deserialize_message, serialize_message

    from eclips_common.wire import WireCodec
    codec = WireCodec(msg_type)
    msg = sample(msg_type)
    values = codec.decode(serialize_message(msg))
    assert values["stamp_sec"] == 12 and values["frame_id"] == "pupil"
    assert deserialize_message(codec.encode(values), msg_type) == msg
    assert _values_equal(codec.decode(codec.encode(values)), values)
    # Empty sequences (a WFS without basis, a DM state without clipping) and empty strings too.
    for name, kind in msg_type.get_fields_and_field_types().items():
        if kind == "sequence<double>":
            setattr(msg, name, to_float64_field(np.zeros(0)))
        elif kind == "string":
            setattr(msg, name, "")
    assert deserialize_message(codec.encode(codec.decode(serialize_message(msg))), msg_type) == msg


def test_wire_codec_refuses_string_arrays_and_names_the_field():
    from eclips_common.wire import WireCodec
    with pytest.raises(TypeError, match="LoopStatus.input_topics"):
        WireCodec(m.LoopStatus)


def test_wire_arrays_are_views_of_the_received_bytes_and_fields_are_checked():
    from eclips_common.wire import WireCodec
    codec = WireCodec(m.WfsFrame)
    image = np.arange(16.0)
    data = codec.encode({"frame_index": 7, "image_e": image.reshape(4, 4), "basis_id": "b"})
    values = codec.decode(data)
    np.testing.assert_array_equal(values["image_e"], image)
    assert not values["image_e"].flags.writeable and values["true_residual_m"].size == 0
    with pytest.raises(ValueError, match="no field"):
        codec.encode({"frame_idx": 7})
    with pytest.raises(ValueError, match="frame_index"):
        codec.encode({"frame_index": -1})
    with pytest.raises(ValueError, match="runs past the message end|truncated"):
        codec.decode(data[:-9])
    with pytest.raises(ValueError, match="not little-endian CDR"):
        codec.decode(b"\x00\x00" + data[2:])


def _same_values(a: dict, b: dict) -> None:
    """Equal field by field, with the same Python types and, for arrays, dtype and bytes (NaN, -0.0)."""
    assert a.keys() == b.keys()
    for name in a:
        assert type(a[name]) is type(b[name]), name
        if isinstance(a[name], np.ndarray):
            assert a[name].dtype == b[name].dtype and a[name].tobytes() == b[name].tobytes(), name
            assert not a[name].flags.writeable and not b[name].flags.writeable, name
        else:
            assert a[name] == b[name], name


@pytest.mark.parametrize("msg_type", [t for t in TYPES if t is not m.LoopStatus])
def test_normalized_values_are_what_the_bytes_decode_to_and_encode_to_the_same_bytes(msg_type):
    """What a reader in the publisher's process is handed, against what one in another process decodes."""
    from rclpy.serialization import serialize_message

    from eclips_common.wire import WireCodec
    codec = WireCodec(msg_type)
    full = codec.decode(serialize_message(sample(msg_type)))
    rng = np.random.default_rng(3)
    # Given as a publisher gives them: ints for doubles, numpy scalars, 2-D and float32 arrays,
    # lists, NaN and -0.0, and missing fields.
    loose = {}
    for name, kind in codec.fields:
        if kind == "double":
            loose[name] = 3
        elif kind.startswith("uint") or kind.startswith("int"):
            loose[name] = np.int64(5)
        elif kind == "sequence<double>":
            loose[name] = np.array([[np.nan, -0.0], [1e-300, 2.5]], dtype=np.float32 if len(loose) % 2 else float)
    loose.pop(next(iter(loose)))
    for values in (full, loose, {}, {name: rng.normal(size=3).tolist() for name, kind in codec.fields
                                     if kind == "sequence<double>"}):
        normalized = codec.normalize(values)
        _same_values(normalized, codec.decode(codec.encode(values)))
        assert codec.encode(normalized) == codec.encode(values)


def test_normalized_arrays_are_copies_and_bad_values_are_refused_as_encode_refuses_them():
    from eclips_common.wire import WireCodec
    codec = WireCodec(m.WfsFrame)
    image = np.arange(16.0).reshape(4, 4)
    values = {"frame_index": 7, "image_e": image}
    normalized = codec.normalize(values)
    image[0, 0] = 99.0                      # the publisher reuses its buffer: the reader's copy stays
    assert normalized["image_e"][0] == 0.0 and not normalized["image_e"].flags.writeable
    # An array read-only down to its memory's owner (a frame its publisher froze) is shared, not
    # copied; a read-only view of memory someone can still write is copied.
    owner = np.arange(32.0)
    owner.flags.writeable = False
    frozen = owner.reshape(2, 4, 4)
    assert np.shares_memory(codec.normalize({"image_e": frozen[1]})["image_e"], owner)
    from_bytes = np.frombuffer(owner.tobytes())   # bytes cannot change either
    assert np.shares_memory(codec.normalize({"image_e": from_bytes})["image_e"], from_bytes)
    view = image.view()
    view.flags.writeable = False
    shared = codec.normalize({"image_e": view})["image_e"]
    image[0, 1] = 5.0
    assert shared[1] == 1.0 and not np.shares_memory(shared, image)
    column = frozen[:, 0, 0]                    # frozen but not contiguous: a contiguous copy
    assert codec.normalize({"image_e": column})["image_e"].tolist() == [0.0, 16.0]
    for bad, problem in [({"frame_idx": 7}, "no field"), ({"frame_index": -1}, "frame_index"),
                         ({"frame_index": 2 ** 70}, "frame_index"), ({"basis_id": 3}, "basis_id"),
                         ({"basis_id": "\ud800"}, "basis_id"), ({"image_e": ["a", "b"]}, "image_e"),
                         ({"exposure_s": "1 ms"}, "exposure_s")]:
        for operation in (codec.normalize, codec.encode):
            with pytest.raises(ValueError, match=problem):
                operation(bad)


def test_the_codec_benchmark_fills_every_loop_message_as_rclpy_reads_it(capsys):
    """benchmarks/bench_codec.py: its messages are valid loop messages, and it prints every type and way."""
    import importlib.util
    from pathlib import Path

    from rclpy.serialization import deserialize_message

    from eclips_common.wire import WireCodec
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_codec.py"
    spec = importlib.util.spec_from_file_location("bench_codec", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    for msg_type, values in bench.loop_values().items():
        message = deserialize_message(WireCodec(msg_type).encode(values), msg_type)
        assert message.header.frame_id == "pupil" and message.basis_id == "sample_b_pca"
    assert bench.main(["--repeats", "1", "--number", "2"]) == 0
    rows = capsys.readouterr().out.splitlines()
    assert rows[1].split() == ["message", "encode", "decode", "normalize", "rclpy", "serialize", "rclpy",
                               "deserialize"]
    assert [row.split()[0] for row in rows[2:]] == ["OpdFrame", "WfsFrame", "DmCommand", "DmState", "sum"]
    assert all(float(value) > 0 for row in rows[2:] for value in row.split()[1:])
