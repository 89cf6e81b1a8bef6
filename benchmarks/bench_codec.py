"""Cost of encoding and decoding the loop's messages: the hot path's codec against rclpy's own.

Run::

    ./eclips exec python benchmarks/bench_codec.py
    ./eclips exec python benchmarks/bench_codec.py --repeats 50 --number 2000

Each loop message type is filled as the nodes fill it in the demo's
configuration (128 px OPD frame, 64 px WFS image, 40 basis modes, 10
controlled) and timed five ways in alternation: ``WireCodec.encode`` and
``WireCodec.decode`` (eclips_common.wire: what a message to another process
costs its two ends), ``WireCodec.normalize`` (what a message to a reader in
the publisher's process costs instead, both ends) and rclpy's
``serialize_message`` and ``deserialize_message`` of the same message (the
baseline: what a node publishing message objects pays). Each figure is the
best of ``--repeats`` batches of ``--number`` calls, in microseconds a call:
on a shared machine the best batch is the one the least disturbed, and every
way is timed in the same rounds.
"""
from __future__ import annotations

import argparse
import timeit

import numpy as np
from rclpy.serialization import deserialize_message, serialize_message

from eclips_common.wire import WireCodec
from eclips_msgs.msg import DmCommand, DmState, OpdFrame, WfsFrame

_HEADER = {"stamp_sec": 1734567890, "stamp_nanosec": 123456789, "frame_id": "pupil"}
_BASIS = "sample_b_pca"


def loop_values(num_basis_modes: int = 40, num_modes: int = 10) -> dict:
    """Field values of each loop message as the nodes publish them in the demo's configuration."""
    rng = np.random.default_rng(0)
    return {
        OpdFrame: {**_HEADER, "frame_index": 1234, "grid_size_px": 128, "pixel_scale_m": 0.0625,
                   "pupil_id": "luvoir_a_128px", "basis_id": _BASIS, "exposure_start_s": 1.233,
                   "exposure_s": 1e-3, "opd_m": 1e-11 * rng.standard_normal(128 * 128),
                   "basis_coefficients_m": 1e-12 * rng.standard_normal(num_basis_modes)},
        WfsFrame: {**_HEADER, "frame_index": 1234, "exposure_start_s": 1.233, "exposure_s": 1e-3,
                   "grid_size_px": 64, "pixel_scale_m": 0.125, "pupil_id": "luvoir_a_128px",
                   "star_magnitude_v": 0.0, "image_e": 1e3 * rng.random(64 * 64), "basis_id": _BASIS,
                   "true_residual_m": 1e-12 * rng.standard_normal(num_basis_modes),
                   "true_disturbance_m": 1e-12 * rng.standard_normal(num_basis_modes)},
        DmCommand: {**_HEADER, "answers_frame_index": 1234, "frame_index": 1234, "exposure_end_s": 1.234,
                    "basis_id": _BASIS, "space": 0, "values_m": 1e-12 * rng.standard_normal(num_modes),
                    "safe_state": False, "estimate_m": 1e-12 * rng.standard_normal(num_basis_modes),
                    "true_residual_m": 1e-12 * rng.standard_normal(num_basis_modes),
                    "true_disturbance_m": 1e-12 * rng.standard_normal(num_basis_modes),
                    "pseudo_open_loop_m": 1e-12 * rng.standard_normal(num_modes)},
        DmState: {**_HEADER, "state_index": 1234, "command_frame_index": 1234, "answers_frame_index": 1234,
                  "applied_time_s": 1.2355, "basis_id": _BASIS, "clipped_actuators": 0,
                  "modal_m": 1e-12 * rng.standard_normal(num_modes), "actuators_m": np.zeros(0)},
    }


def time_codecs(repeats: int, number: int) -> dict[str, dict[str, float]]:
    """Best time a call [us] of each way for each message type."""
    out = {}
    for msg_type, values in loop_values().items():
        codec = WireCodec(msg_type)
        data = codec.encode(values)
        message = deserialize_message(data, msg_type)
        # Not the bytes: Fast CDR leaves its padding bytes as they were in its buffer.
        if deserialize_message(serialize_message(message), msg_type) != message:
            raise RuntimeError(f"{msg_type.__name__}: rclpy does not read back what it writes")
        ways = {"encode": lambda: codec.encode(values), "decode": lambda: codec.decode(data),
                "normalize": lambda: codec.normalize(values),
                "rclpy serialize": lambda: serialize_message(message),
                "rclpy deserialize": lambda: deserialize_message(data, msg_type)}
        best = dict.fromkeys(ways, float("inf"))
        for _ in range(repeats):
            for name, call in ways.items():
                best[name] = min(best[name], timeit.timeit(call, number=number) / number)
        out[msg_type.__name__] = {name: 1e6 * seconds for name, seconds in best.items()}
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=30, help="batches of each way (the best counts)")
    parser.add_argument("--number", type=int, default=1000, help="calls a batch")
    args = parser.parse_args(argv)
    if args.repeats < 1 or args.number < 1:
        parser.error("--repeats and --number must be >= 1")
    results = time_codecs(args.repeats, args.number)
    ways = list(next(iter(results.values())))
    print(f"best of {args.repeats} batches of {args.number} calls, us a call")
    print(f"{'message':<10}" + "".join(f"{way:>19}" for way in ways))
    for name, row in results.items():
        print(f"{name:<10}" + "".join(f"{row[way]:19.2f}" for way in ways))
    totals = {way: sum(row[way] for row in results.values()) for way in ways}
    print(f"{'sum':<10}" + "".join(f"{totals[way]:19.2f}" for way in ways))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
