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


def write_sample_bag(folder: Path, sample: str, duration_s: float = DEFAULT_DURATION_S,
                     rate_hz: float = DEFAULT_RATE_HZ, grid_size_px: int = DEFAULT_GRID_SIZE_PX,
                     seed: int = DEFAULT_SEED, msg_dir: Path | None = None, force: bool = False) -> Path:
    """Write (or keep, when present and valid) the bag of one synthetic sample.

    Raises
    ------
    FileExistsError
        If a bag is there but invalid and ``force`` is not set.
    """
    path = Path(folder) / bag_name(sample)
    if path.exists() and not force:
        if is_valid_bag(path, int(round(duration_s * rate_hz))):
            return path
        raise FileExistsError(f"{path} exists but is not a valid {int(round(duration_s * rate_hz))}-frame "
                              "bag (use --force to rewrite it)")
    series = generate_sample(sample, duration_s, rate_hz, grid_size_px, seed)
    if path.exists():
        shutil.rmtree(path)
    bags.write_opd_bag(path, series, basis=pca(series), msg_dir=msg_dir, progress=True)
    return path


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
    status = 0
    for sample in args.samples:
        existed = (args.folder / bag_name(sample)).exists() and not args.force
        try:
            path = write_sample_bag(args.folder, sample, args.duration_s, args.rate_hz,
                                    args.grid_size_px, args.seed, args.msg_dir, args.force)
        except FileExistsError as error:
            print(f"error: {error}", file=sys.stderr)
            status = 1
            continue
        except (ValueError, FileNotFoundError, OSError) as error:
            print(f"error: {sample}: {error}", file=sys.stderr)
            return 2
        print(f"{path}: {'present and valid, skipped' if existed else 'written'}")
    return status


if __name__ == "__main__":
    sys.exit(make_bags_main())
