"""Tune a controller's gains by gradient on a closed-loop simulation cost (or the thesis' Lyapunov
criterion), robustly over a Monte Carlo ensemble of perturbed vehicles.

    python3 tuning/optimize_gains.py                       # default: new hierarchical law on the γ step
    python3 tuning/optimize_gains.py --controller original --objective cvar --ensemble 8
    python3 tuning/optimize_gains.py --controller feedback_linearization --scenario parker_climb --duration 100
    python3 tuning/optimize_gains.py --controller backstepping --duration 60 --objective nominal
    python3 tuning/optimize_gains.py --controller output_feedback --duration 30 --objective nominal
    python3 tuning/optimize_gains.py --controller original --objective lyapunov --steps 100 --starts 50

The same job as ``hsvjax tune`` (docs/cli.md), with the same flags; this script keeps its
compilation cache in the repository's ``.jax_cache`` (or ``$JAX_COMPILATION_CACHE_DIR``).

Prints progress and the before/after cost, and writes to ``--out`` (default ``out/tuning``):
``gains.json`` (the tuned gains), ``report.json`` (before and after), ``history.csv`` (cost,
gradient norm, gains, wall time per iteration), ``convergence.png`` and ``before_after.png`` (time
histories of the scenario on the nominal vehicle with hard saturation, before and after).

The folder is created and locked before tuning (a second job on the same ``--out`` is refused; an
unwritable one fails at once). The files are written as one set: each to a temporary file, renamed
into place together, then ``done.json`` (``"status": "complete"``, or ``"interrupted"``) lists
them; a folder without ``done.json`` holds no finished set. ``checkpoint.npz`` holds the tuner's
state after every iteration (``--resume`` goes on from it). Ctrl-C during tuning stops it and
writes the best gains so far as a set marked ``interrupted`` (exit status 130).
"""

from __future__ import annotations

import os
import sys

from hsvjax_cli import _tune_job as job
from hsvjax_cli import tune as flags

OutputFolder = job.OutputFolder  # tests/test_main_job.py holds a folder as a running job does
CACHE = os.environ.get(
    "JAX_COMPILATION_CACHE_DIR", os.path.join(os.path.dirname(__file__), "..", ".jax_cache")
)


def parse_args(argv=None):
    """``(parser, args)``: the command line, every flag checked (one-line error, exit status 2)."""
    return flags.parse_args(argv, prog="optimize_gains.py", description=__doc__.split("\n\n")[0])


def main(argv=None):
    p, args = parse_args(argv)
    return job.main(p, args, cache_dir=CACHE)


if __name__ == "__main__":
    sys.exit(main())
