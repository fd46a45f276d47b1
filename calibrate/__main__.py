"""``python -m calibrate``: the same command as ``simsim calibrate`` (the CLI lives in studies)."""

import sys

from studies.cli import app

if __name__ == "__main__":
    sys.exit(app(["calibrate", *sys.argv[1:]], prog_name="python -m calibrate"))
