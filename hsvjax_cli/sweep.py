"""``hsvjax sweep`` (and ``tuning/sweep.py``): the Monte Carlo robustness study's flags and their
checks. This module imports neither JAX nor hsvjax; the job itself is :mod:`hsvjax_cli._sweep_job`."""

from __future__ import annotations

import argparse

from ._args import HelpFormatter, check_vehicle_file, integer, read_gains_file

CASES = ("original-2%", "new-2%", "newown-2%", "original-20%", "new-20%", "newown-20%")
#: the hierarchical laws' gains (``hj.controllers.HierarchicalGains``), the names --gains may hold
GAIN_NAMES = ("K1", "K2", "K3", "K4")

HELP = "Monte Carlo robustness study of the hierarchical laws on the flight-path-angle step"
DESCRIPTION = """\
Monte Carlo robustness study of the hierarchical controllers on the flight-path-angle step (the
set-up of the robustness thesis' Chapter 5), 2 % and 20 % cases. Plant three_mode (or --vehicle)
perturbed by hj.uncertainty.table_5_1(level), scenario fpa_step (7 s, gamma 0 -> 1 deg at Mach 10);
each sampled plant is trimmed at its own start, the controllers are designed once on the nominal
vehicle. Each case is one resumable hj.sweep folder (--out/<case>): stop at any time and start
again to go on. Writes report.md (statistics, the share within +-5/10/20 % of the nominal run,
regression coefficients, failures) and the figures fan_*.png, hist_*.png to --out."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--n", type=integer(1), default=3000, help="runs per case")
    p.add_argument(
        "--cases",
        nargs="+",
        default=None,
        choices=CASES,
        metavar="CASE",
        help="cases to run, of " + ", ".join(CASES).replace("%", "%%") + " (default: all)",
    )
    p.add_argument("--out", default="runs/thesis_mc", help="output folder")
    p.add_argument("--chunk-size", type=integer(1), default=256, help="runs per chunk file")
    p.add_argument("--seed", type=integer(0), default=1, help="PRNG seed of the samples")
    p.add_argument(
        "--dask-workers",
        type=integer(0),
        default=0,
        help="run chunks on a LocalCluster of this many workers (0: in this process)",
    )
    p.add_argument(
        "--ad", action="store_true", help="AD sensitivities at the nominal vehicle (slow compile)"
    )
    p.add_argument(
        "--vehicle",
        metavar="FILE",
        default=None,
        help="nominal vehicle file (.toml/.json, hj.load_vehicle; default the preset three_mode)",
    )
    p.add_argument(
        "--gains",
        metavar="FILE",
        default=None,
        help="fly these gains (a gains.json of hsvjax tune --controller new or original: K1..K4, "
        "the others kept) in every case, instead of the thesis' (K2 = 0.2 for original)",
    )


def check(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Every refusal is ``p.error`` (one line, exit status 2), before anything is written."""
    args.cases = list(CASES) if args.cases is None else args.cases
    check_vehicle_file(p, args.vehicle)
    args.flown_gains = read_gains_file(p, args.gains)
    if args.flown_gains is not None:
        bad = sorted(set(args.flown_gains) - set(GAIN_NAMES))
        if bad:
            p.error(
                f"--gains {args.gains}: {', '.join(bad)} are not gains of the hierarchical laws "
                f"(the sweep flies {', '.join(GAIN_NAMES)})."
            )
        lists = sorted(k for k, v in args.flown_gains.items() if isinstance(v, list))
        if lists:
            p.error(f"--gains {args.gains}: {', '.join(lists)} must be numbers, not lists.")


def parse_args(argv=None, *, prog=None, description=DESCRIPTION):
    """``(parser, args)``: the command line, every flag checked."""
    p = argparse.ArgumentParser(prog=prog, description=description, formatter_class=HelpFormatter)
    add_arguments(p)
    args = p.parse_args(argv)
    check(p, args)
    return p, args


def run(p: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    """Run the study (imports JAX and hsvjax); returns the exit status."""
    from ._sweep_job import main

    return main(p, args)
