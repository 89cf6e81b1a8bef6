"""Timing of the disturbance chain, each figure beside a baseline from the same run.

* generation of sample B (modal, no frames) and its PCA;
* bag writing (synthesis + CDR + zstd MCAP) against raw rosbags writing of the
  same number of pre-serialised, same-size messages;
* replay throughput (`TelescopeSource.opd_m`) against a bare numpy copy of the
  same frames.

Run: ``ECLIPS_MSGS_DIR=src/eclips_msgs/msg python benchmarks/bench_disturbance.py [--grid 128]``
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.rosbag2.enums import CompressionFormat, CompressionMode

from eclips_disturbance import bags, pca, replay, synthetic


def _timed(fn):
    start = time.perf_counter()
    result = fn()
    return result, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grid", type=int, default=128)
    parser.add_argument("--duration-s", type=float, default=20.0)
    parser.add_argument("--replay-frames", type=int, default=2000)
    args = parser.parse_args()

    series, t_gen = _timed(lambda: synthetic.generate_sample("B", args.duration_s, grid_size_px=args.grid))
    basis, t_pca = _timed(lambda: pca.pca(series))
    print(f"sample B, {series.num_frames} frames of {args.grid} px: generation {t_gen:.2f} s, PCA {t_pca:.2f} s")

    with tempfile.TemporaryDirectory() as tmp:
        _, t_bag = _timed(lambda: bags.write_opd_bag(Path(tmp) / "b", series, basis=basis))
        typestore = bags.make_typestore()
        payload = np.random.default_rng(0).standard_normal(args.grid**2)
        msg = typestore.types[bags.OPD_MSGTYPE](
            header=typestore.types["std_msgs/msg/Header"](
                stamp=typestore.types["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id=""),
            frame_index=0, grid_size_px=args.grid, pixel_scale_m=0.1, pupil_id="p", basis_id="",
            exposure_start_s=0.0, exposure_s=0.0, opd_m=payload)
        raw = typestore.serialize_cdr(msg, bags.OPD_MSGTYPE)

        def raw_write():
            writer = Writer(Path(tmp) / "raw", version=9, storage_plugin=StoragePlugin.MCAP)
            writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
            with writer:
                connection = writer.add_connection(bags.OPD_TOPIC, bags.OPD_MSGTYPE, typestore=typestore)
                for k in range(series.num_frames):
                    writer.write(connection, k * 2_500_000, raw)
        _, t_raw = _timed(raw_write)
    print(f"bag writing: {t_bag:.2f} s ({series.num_frames / t_bag:.0f} frames/s); "
          f"baseline raw rosbags write of {len(raw)} B messages: {t_raw:.2f} s "
          f"({series.num_frames / t_raw:.0f} frames/s)")

    for rate_hz in (100.0, 1000.0):
        source, t_build = _timed(lambda: replay.TelescopeSource.from_series(series, rate_hz, basis=basis))
        n = args.replay_frames
        _, t_replay = _timed(lambda: [source.opd_m(k) for k in range(n)])
        _, t_avg = _timed(lambda: [source.exposure_averaged_opd_m(k, 1.0 / rate_hz) for k in range(n)])
        cube = series.opd_frames_m(0, min(n, series.num_frames))
        out = np.empty_like(cube[0])
        _, t_copy = _timed(lambda: [np.copyto(out, cube[k % cube.shape[0]]) for k in range(n)])
        print(f"replay at {rate_hz:.0f} Hz: setup {t_build:.2f} s, opd_m {n / t_replay:.0f} frames/s, "
              f"exposure-averaged {n / t_avg:.0f} frames/s (first call builds the stream); "
              f"baseline numpy copy of stored frames {n / t_copy:.0f} frames/s")


if __name__ == "__main__":
    main()
