"""Command line: write the default synthetic bags.

``make_bags_main`` writes samples A, B, C and the random pistons (20 s at
400 Hz, 128 px) as bags ``sample_a``, ``sample_b``, ``sample_c``, ``pistons``
in a folder (default ``bags/``), each with its PCA basis. A bag already there
and valid (readable, the expected frame count, a basis) is skipped; an invalid
one is reported and left alone unless ``--force`` is given.
"""
from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from . import bags
from .pca import pca
from .synthetic import (DEFAULT_DURATION_S, DEFAULT_RATE_HZ, DEFAULT_SEED, SAMPLE_NAMES,
                        generate_sample)
from .pupil import DEFAULT_GRID_SIZE_PX


def bag_name(sample: str) -> str:
    """Directory name of a sample's bag, e.g. ``"sample_b"``."""
    return "pistons" if sample == "pistons" else f"sample_{sample.lower()}"


def is_valid_bag(path: Path, num_frames: int) -> bool:
    """True when ``path`` is a readable OPD bag of ``num_frames`` frames with a basis."""
    try:
        return bags.bag_message_count(path) == num_frames and bags.load_basis(path) is not None
    except (ValueError, OSError, KeyError):
        return False


def make_bags_main(argv: list[str] | None = None) -> int:
    """Write the default bags; returns the exit status."""
    parser = argparse.ArgumentParser(description="Write the synthetic telescope OPD bags.")
    parser.add_argument("folder", nargs="?", type=Path, default=Path("bags"))
    parser.add_argument("--samples", nargs="+", choices=SAMPLE_NAMES, default=list(SAMPLE_NAMES))
    parser.add_argument("--duration-s", type=float, default=DEFAULT_DURATION_S)
    parser.add_argument("--rate-hz", type=float, default=DEFAULT_RATE_HZ)
    parser.add_argument("--grid-size-px", type=int, default=DEFAULT_GRID_SIZE_PX)
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED)
    parser.add_argument("--msg-dir", type=Path, help="eclips_msgs .msg folder (default: ament index)")
    parser.add_argument("--force", action="store_true", help="rewrite bags already present")
    args = parser.parse_args(argv)
    num_frames = int(round(args.duration_s * args.rate_hz))
    status = 0
    for sample in args.samples:
        path = args.folder / bag_name(sample)
        if path.exists() and not args.force:
            if is_valid_bag(path, num_frames):
                print(f"{path}: present and valid, skipped")
            else:
                print(f"error: {path} exists but is not a valid {num_frames}-frame bag "
                      "(use --force to rewrite it)", file=sys.stderr)
                status = 1
            continue
        try:
            series = generate_sample(sample, args.duration_s, args.rate_hz, args.grid_size_px, args.seed)
            if path.exists():
                shutil.rmtree(path)
            bags.write_opd_bag(path, series, basis=pca(series), msg_dir=args.msg_dir, progress=True)
        except (ValueError, FileNotFoundError, OSError) as error:
            print(f"error: {sample}: {error}", file=sys.stderr)
            return 2
        print(f"{path}: written")
    return status


if __name__ == "__main__":
    sys.exit(make_bags_main())
