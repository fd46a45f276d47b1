"""``python -m calibrate``: recalibrate the white-light law in this process (model §14).

The same calculation as ``simsim calibrate`` with the same options and outputs, run serially in
this process (with a progress bar).  ``simsim calibrate`` runs the same tasks on the parallel,
resumable runner of the studies layer; this entry point stays below that layer, so it needs
nothing but :mod:`calibrate.core`.  Input errors exit with status 2 and one line.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from calibrate.core import check_calibration_options, run_calibration, summary_line
from fullsim.mission.config import ConfigError, load_config
from fullsim.mission.io import code_version, command_line


class _Parser(argparse.ArgumentParser):
    """Usage errors as one line and exit status 2, like every input error."""

    def error(self, message: str):
        print(f"error: {message} (see 'python -m calibrate --help')", file=sys.stderr)
        sys.exit(2)


def main(argv: list[str] | None = None) -> int:
    """Parse the options, run the calibration and print where it went; return the exit code."""
    ap = _Parser(prog="python -m calibrate", description=__doc__.split("\n")[0])
    ap.add_argument("--config", type=Path, default=None, help="TOML run file (configs/*.toml)")
    ap.add_argument(
        "--out", type=Path, default=Path("out/calibration/white_light_calibration.json")
    )
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--mags", default="7,8,9,10,11,12", help="science magnitudes")
    ap.add_argument("--n-per-mag", type=int, default=8, help="observations per magnitude")
    ap.add_argument("--batch", type=int, default=8, help="observations per task")
    args = ap.parse_args(argv)
    try:
        cfg = load_config(args.config)
        if args.seed is not None:
            cfg = cfg.with_overrides(run={"seed": args.seed})
        mags = check_calibration_options(args.mags, args.n_per_mag, args.batch)
    except (ConfigError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        rec = run_calibration(
            cfg, cfg.run.seed, args.out, magnitudes=mags, n_per_mag=args.n_per_mag,
            batch=args.batch, command=command_line(), plot_path=args.out.with_suffix(".png"),
            code_version=code_version(),
        )  # fmt: skip
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(summary_line(rec, args.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
