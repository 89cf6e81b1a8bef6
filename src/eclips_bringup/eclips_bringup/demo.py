"""The main job: a closed loop on the built-in sample B, recorded, then analysed.

Sample B of the synthetic LUVOIR-A series (9.9 pm rms), integrator on the first
10 PCA modes with gains optimised by the analytic model, 1 kHz, 64 px Zernike
WFS, M_V = 0 (a bright star: the regime where the integrator helps), 5 s
of loop time in lockstep (simulated time, deterministic), the loop's nodes
composed in one process and the recorder in another (``--deployment``). The
analysis then reads the run's bag and writes its report.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .loop import add_run_arguments, run_loop, spec_from_arguments


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="eclips demo", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_run_arguments(parser)
    args = parser.parse_args(argv)
    from eclips_analysis.analyze import main as analyze
    from .prepare import prepare_run
    spec = spec_from_arguments(args)
    run_dir = (args.run_dir or Path("runs") / spec.name()).resolve()
    params_file = prepare_run(spec, run_dir, args.bags_dir, args.cache_dir)
    status = run_loop(str(params_file))
    if status != 0:
        return status
    return analyze([str(run_dir / "bag"), "--output-dir", str(run_dir / "report")])


if __name__ == "__main__":
    sys.exit(main())
