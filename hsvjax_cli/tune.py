"""``hsvjax tune`` (and ``tuning/optimize_gains.py``): the main job's flags and their checks.

This module imports neither JAX nor hsvjax; the job itself is :mod:`hsvjax_cli._tune_job`."""

from __future__ import annotations

import argparse
import math

from ._args import SCENARIOS, HelpFormatter, check_vehicle_file, integer, number, read_gains_file

CONTROLLERS = ("new", "original", "feedback_linearization", "backstepping", "output_feedback")
OLD_CONTROLLERS = {"c1": "feedback_linearization"}  # earlier names (deprecated, still accepted)
OBJECTIVES = ("mean", "cvar", "nominal", "lyapunov")
CHECKPOINT = "checkpoint.npz"

HELP = "tune a controller's gains on a closed-loop simulation cost (the main job)"
DESCRIPTION = """\
Tune a controller's gains by gradient on a closed-loop simulation cost (or the robustness thesis'
Lyapunov criterion), robustly over a Monte Carlo ensemble of perturbed vehicles. Writes gains.json,
report.json, history.csv, convergence.png and before_after.png to --out as one set, then done.json;
checkpoint.npz after every iteration (--resume goes on from it). Ctrl-C writes the best gains so far
(status "interrupted", exit status 130)."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--controller",
        default="new",
        choices=CONTROLLERS,
        type=lambda c: OLD_CONTROLLERS.get(c, c),
        help="new | original (the thesis' hierarchical laws) | feedback_linearization (Parker et al."
        " 2007) | backstepping (Sun et al.'s adaptive backstepping, altitude_profile)"
        " | output_feedback (Hou et al. 2015's output-feedback DSC, climb_output_feedback)",
    )
    p.add_argument(
        "--scenario",
        default=None,
        choices=SCENARIOS,
        help="default: fpa_step for new/original, parker_climb for feedback_linearization, "
        "altitude_profile for backstepping, climb_output_feedback for output_feedback",
    )
    p.add_argument(
        "--duration",
        type=number(0.0, math.inf),
        default=None,
        help="shorten/lengthen the scenario (s, > 0)",
    )
    p.add_argument(
        "--objective",
        default="mean",
        choices=OBJECTIVES,
        help="mean | cvar (risk over the ensemble) | nominal (one vehicle) | lyapunov (the "
        "thesis' criterion on a grid of conditions; new/original only)",
    )
    p.add_argument(
        "--ensemble",
        type=integer(1),
        default=None,
        help="number of perturbed training vehicles (default 3; mean and cvar only)",
    )
    p.add_argument(
        "--rel",
        type=number(0.0, 1.0, lo_open=False),
        default=None,
        help="perturbation (fraction, default 0.05) of m, Iyy, CM_alpha, CL_alpha, CL_de, CD_0",
    )
    p.add_argument(
        "--beta",
        type=number(0.0, 1.0, lo_open=False),
        default=None,
        help="CVaR level in [0, 1) (default 0.75; cvar only)",
    )
    p.add_argument("--steps", type=integer(1), default=60, help="optimiser iterations (the budget)")
    p.add_argument(
        "--patience",
        type=integer(1),
        default=15,
        help="stop after this many iterations without improvement",
    )
    p.add_argument(
        "--starts",
        type=integer(0),
        default=0,
        help="random starting samples before the gradient steps",
    )
    p.add_argument(
        "--gradient",
        default="auto",
        choices=("auto", "forward", "reverse"),
        help="auto (forward mode for up to 4 free parameters, 16 with --no-native-loops, else "
        "reverse) | forward | reverse (checkpointed, checkpoints sized to the run)",
    )
    p.add_argument(
        "--method",
        default="adam",
        choices=("adam", "lbfgs"),
        help="adam (optax.adam on clipped gradients) | lbfgs (optax.lbfgs)",
    )
    p.add_argument(
        "--lr",
        type=number(0.0, math.inf),
        default=0.15,
        help="Adam learning rate (unconstrained parameters)",
    )
    p.add_argument("--seed", type=integer(0), default=0, help="PRNG seed (ensembles, --starts)")
    p.add_argument(
        "--vehicle",
        metavar="FILE",
        default=None,
        help="vehicle file (.toml/.json, hj.load_vehicle) to tune on (default: the preset "
        "parker2007 for feedback_linearization, three_mode for the others)",
    )
    p.add_argument(
        "--gains",
        metavar="FILE",
        default=None,
        help="start from the gains of this gains.json (one a tune run wrote; a subset of the "
        "controller's gains may be given)",
    )
    p.add_argument("--out", default="out/tuning", help="output folder")
    p.add_argument(
        "--resume",
        action="store_true",
        help=f"go on from --out's {CHECKPOINT} (same flags; --steps counts the iterations done)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--xla-default-emitters",
        action="store_true",
        help="keep XLA's default CPU kernel emitters (faster for large --ensemble; by default the "
        "job calls hj.prefer_compile_speed(), since a few-vehicle tuning run is compile-bound)",
    )
    p.add_argument(
        "--xla-threads",
        action="store_true",
        help="keep XLA's CPU thread pool (by default the job calls hj.prefer_single_thread(): "
        "its programs are small and run one at a time)",
    )
    p.add_argument(
        "--no-native-loops",
        action="store_true",
        help="leave XLA's solver loops to its runtime (by default the job calls "
        "hj.prefer_native_loops(): each small solver loop compiles to one native function)",
    )


def check(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Refuse flags that would be ignored (a run must be the one asked for) and fill the defaults
    that depend on the objective; every refusal is ``p.error`` (one line, exit status 2)."""
    if args.objective == "lyapunov":
        if args.controller not in ("new", "original"):
            p.error(
                "--objective lyapunov: the Lyapunov criterion is the hierarchical laws'; use "
                "--controller new or original."
            )
        for flag in ("scenario", "duration", "ensemble", "rel", "beta"):
            if getattr(args, flag) is not None:
                p.error(f"--{flag} does not apply to --objective lyapunov (a grid of conditions).")
    if args.objective == "nominal":
        for flag in ("ensemble", "rel", "beta"):
            if getattr(args, flag) is not None:
                p.error(f"--{flag} does not apply to --objective nominal (one vehicle).")
    if args.beta is not None and args.objective != "cvar":
        p.error("--beta is the CVaR level: it applies to --objective cvar only.")
    if args.method == "lbfgs" and args.lr != p.get_default("lr"):
        p.error("--lr is Adam's learning rate; --method lbfgs takes its step by line search.")
    check_vehicle_file(p, args.vehicle)
    args.start_gains = read_gains_file(p, args.gains)
    args.ensemble = 3 if args.ensemble is None else args.ensemble
    args.rel = 0.05 if args.rel is None else args.rel
    args.beta = 0.75 if args.beta is None else args.beta


def parse_args(argv=None, *, prog=None, description=DESCRIPTION):
    """``(parser, args)``: the command line, every flag checked (argparse's one-line error and
    exit status 2)."""
    p = argparse.ArgumentParser(prog=prog, description=description, formatter_class=HelpFormatter)
    add_arguments(p)
    args = p.parse_args(argv)
    check(p, args)
    return p, args


def run(p: argparse.ArgumentParser, args: argparse.Namespace, *, cache_dir=None) -> int:
    """Run the job (imports JAX and hsvjax); returns the exit status."""
    from ._tune_job import main

    return main(p, args, cache_dir=cache_dir)
