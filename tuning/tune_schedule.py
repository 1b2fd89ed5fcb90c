"""Tune the envelope gain schedule end to end: a cheap linear warm start, then gradients through the
nonlinear runs it must fly, then validation on held-out vehicles with hard saturation.

    python3 tuning/tune_schedule.py                    # 31 parameters
    python3 tuning/tune_schedule.py --small            # a quick look (minutes)
    python3 tuning/tune_schedule.py --warm-start       # stage 1 first: the linear objective

The schedule: an LQI designed on the exact linearization at six (Mach, q-bar) design points of
Parker et al. 2007's climb envelope (Mach 8, 9, 10 at 1000 and 2000 psf), interpolated by a
normalised Gaussian radial basis, with back-calculation anti-windup (starting at 1/s) on its error
integrators (``hj.tuning.default_schedule``). Its parameters: per design point the log10
multipliers of the Bryson weights of the two error integrals, the two commands and the speed (30),
and the log10 of the anti-windup rate (31; ``--fixed-anti-windup`` keeps it at 1/s).

Stage 1 (``--warm-start``, off by default: on this objective its optimum flies worse than the
Bryson weights): L-BFGS on the closed-form linear envelope objective with the actuator limits
(``hj.tuning.linear_warm_start_objective``: no simulation). Stage 2 (``--steps``):
Adam through the simulations of the envelope runs (``hj.tuning.envelope_runs``: the climb, and 0.5 deg
flight-path and 100 ft/s speed steps at Mach 8, 9 and 10) on a training ensemble of vehicles (+-5 %
on mass, inertia and the main aerodynamic coefficients), smooth saturation (``--sharpness``), a penalty on commands
beyond the operating limits, the departure barrier, and each run's error normalised by the starting
schedule's (``hj.tuning.envelope_objective``), the runs' costs aggregated by their power mean of
exponent ``--worst-run-power``: the runs the schedule helps least weigh most. By default two legs, a
continuation: 150 steps at exponent 4, then 100 at exponent 8 from the best of the first (the
exponent is an array, so both legs run one compiled gradient). Reverse-mode gradients with
checkpoints sized to the runs. The climb is trained on its first ``--train-climb`` seconds. The training ensemble is the one
of seed 0 of ``tuning/compare_optimizers.py --objective simulation`` (``--seed``), so the script
shares its compiled programs (persistent compilation cache) and its objective.

Validation flies every run in full, with hard saturation, on ``--held-out`` vehicles drawn from
another key, for the Bryson schedule (no anti-windup; the untuned baseline), the starting schedule
(Bryson weights with anti-windup), the schedule after stage 1 and after stage 2.

Writes to ``--out`` (default ``out/tune_schedule``): ``schedule.json`` (the tuned controller:
``hj.controllers.ScheduledLQI.load``), ``gains.json``, ``history.csv``, ``validation.json``,
``convergence.png`` and ``validation.png``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

#: the names of ``hj.tuning.envelope_runs`` (listed here so that --help does not import JAX)
RUN_NAMES = (
    "climb",
    "gamma M8 q1800",
    "gamma M9 q1500",
    "gamma M10 q1300",
    "V M8 q1800",
    "V M9 q1500",
    "V M10 q1300",
)


def parse_args(argv=None):
    p = argparse.ArgumentParser(
        prog="tune_schedule.py",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    pos = lambda typ: lambda s: _positive(s, typ)
    p.add_argument(
        "--steps",
        type=_list(int, 1),
        default=(150, 100),
        help="Adam steps through the simulations; a comma-separated list gives one leg per entry "
        "(a continuation, each leg starting from the best of the one before, with "
        "--worst-run-power's entry of the same place)",
    )
    p.add_argument(
        "--fixed-anti-windup",
        dest="tune_anti_windup",
        action="store_false",
        help="keep the anti-windup rate at 1/s (30 parameters instead of 31)",
    )
    p.add_argument("--lr", type=pos(float), default=0.05, help="Adam learning rate (log10 units)")
    p.add_argument("--warm-start", action="store_true", help="stage 1 first: the linear warm start")
    p.add_argument(
        "--linear-steps", type=int, default=40, help="L-BFGS steps of the linear warm start"
    )
    p.add_argument("--train", type=pos(int), default=2, help="training vehicles")
    p.add_argument("--held-out", type=pos(int), default=6, help="held-out validation vehicles")
    p.add_argument(
        "--train-climb", type=pos(float), default=200.0, help="seconds of the climb in training"
    )
    p.add_argument(
        "--worst-run-power",
        type=_list(float, 1.0),
        default=(4.0, 8.0),
        help="the runs' costs (each a ratio to the start's) are aggregated by their power mean "
        "with this exponent (hj.tuning.PowerMean): 1 the mean, larger weighs the worst run more; "
        "a comma-separated list, one per leg of --steps (the exponent is an array: the legs share "
        "one compiled gradient)",
    )
    p.add_argument(
        "--sharpness",
        type=pos(float),
        default=50.0,
        help="sharpness of the training's smooth saturation (hj.SmoothClip): larger is closer to "
        "the hard clip the validation flies",
    )
    p.add_argument(
        "--runs",
        type=lambda t: tuple(x.strip() for x in t.split(",") if x.strip()),
        default=None,
        help="tune and validate only these envelope runs (comma-separated names: "
        + ", ".join(repr(n) for n in RUN_NAMES)
        + "); default all",
    )
    p.add_argument(
        "--init",
        metavar="GAINS_JSON",
        default=None,
        help="start stage 2 from the gains of an earlier run's gains.json (to refine it with other "
        "options; the run scales stay those of the Bryson start, so costs compare across runs)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the training ensemble")
    p.add_argument("--small", action="store_true", help="a quick look: short runs, few steps")
    p.add_argument("--out", default="out/tune_schedule", help="output folder")
    args = p.parse_args(argv)
    if len(args.steps) != len(args.worst_run_power):
        if len(args.worst_run_power) == 1:
            args.worst_run_power = args.worst_run_power * len(args.steps)
        elif len(args.steps) == 1:
            args.steps = args.steps * len(args.worst_run_power)
        else:
            p.error(
                f"--steps has {len(args.steps)} legs and --worst-run-power {len(args.worst_run_power)}"
                "; give as many of each (or one of either)"
            )
    if args.linear_steps < 0:
        p.error(f"--linear-steps must be >= 0, got {args.linear_steps}")
    if args.runs is not None:
        bad = [n for n in args.runs if n not in RUN_NAMES]
        if bad or not args.runs:
            p.error(f"--runs: unknown {bad}; choose from {', '.join(RUN_NAMES)}")
    return args


def _list(typ, least):
    """An argparse type: a comma-separated list of numbers >= ``least``, as a tuple."""

    def parse(text):
        try:
            vals = tuple(typ(x) for x in text.split(",") if x.strip())
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{text!r}: give {typ.__name__} numbers, comma-separated"
            ) from None
        if not vals or any(not (v >= least) for v in vals):
            raise argparse.ArgumentTypeError(f"{text!r}: give numbers >= {least}, comma-separated")
        return vals

    return parse


def _positive(s, typ):
    try:
        v = typ(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{s!r} is not a {typ.__name__}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"must be positive, got {s}")
    return v


def main(argv=None):
    args = parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    import hsvjax as hj

    hj.prefer_sequential_scheduler()  # before the first computation (XLA reads its flags once)
    hj.prefer_single_thread()
    hj.prefer_native_loops()
    hj.enable_x64()
    hj.enable_compilation_cache()
    import jax
    import numpy as np
    import optax

    from hsvjax import tuning as tu

    t_all = time.perf_counter()
    veh = hj.presets.parker2007()
    model = hj.uncertainty.scale_model(rel=0.05)
    n_train, n_held = (2, 2) if args.small else (args.train, args.held_out)
    train = model.sample_vehicles(veh, jax.random.fold_in(jax.random.key(args.seed), 1), n_train)
    held = model.sample_vehicles(veh, jax.random.key(10_000), n_held)
    if args.small:
        runs = tu.envelope_runs(
            veh, points=tu.ENVELOPE_POINTS[1:], climb_duration=60.0, speed_duration=20.0
        )
        train_runs = runs
        args.steps = tuple(min(n, 3) for n in args.steps)
        args.linear_steps = min(args.linear_steps, 10)
    else:
        runs = tu.envelope_runs(veh)
        train_runs = tu.envelope_runs(veh, climb_duration=args.train_climb)
        if tuple(runs) != RUN_NAMES:
            raise RuntimeError(f"tune_schedule.RUN_NAMES is out of date: the runs are {list(runs)}")
        if args.runs is not None:
            runs = {n: runs[n] for n in args.runs}
            train_runs = {n: train_runs[n] for n in args.runs}

    bryson = tu.default_schedule(veh, anti_windup=None)
    start = tu.default_schedule(veh)
    space = tu.scheduled_lqi_space(
        start, anti_windup=(-2.0, 2.0) if args.tune_anti_windup else None
    )
    n_par = sum(int(np.size(v)) for v in space.params().values())
    print(
        f"schedule: {start.n_points} design points, {n_par} free parameters; "
        f"{len(train_runs)} training runs x {n_train} vehicles, {len(runs)} validation runs x "
        f"{n_held} held-out vehicles",
        flush=True,
    )

    # the objective: each run's error normalised by the starting schedule's
    t = time.perf_counter()
    clip = hj.SmoothClip(args.sharpness)
    scales = tu.run_scales(start, train_runs, train, saturation=clip)
    obj = tu.envelope_objective(
        train_runs,
        train,
        scales=scales,
        over_runs=tu.PowerMean(args.worst_run_power[0]),
        saturation=clip,
    )
    prob = tu.Problem(space, start, obj)
    print(f"run scales (starting schedule, training vehicles): {time.perf_counter() - t:.0f} s")
    for name, s in scales.items():
        print(f"  {name:18s} {s:.3f}")
    gradient = tu.Reverse(checkpoints=tu.checkpoints_for(prob, margin=2.0))
    t = time.perf_counter()
    t_eval, ratio = tu.gradient_cost_ratio(prob, gradient=gradient, pairs=5)
    print(
        f"one evaluation {1000 * t_eval:.0f} ms, one gradient {ratio:.2f} evaluations "
        f"({gradient.checkpoints} checkpoints; compiled and timed in {time.perf_counter() - t:.0f} s)",
        flush=True,
    )

    # stage 1: the linear warm start (weights only; the anti-windup rate stays)
    params = space.params()
    stage1 = dict(used=False, wall=0.0, evaluations=0.0)
    if args.warm_start and args.linear_steps:
        t = time.perf_counter()
        lin_space = tu.scheduled_lqi_space(start)
        lin_obj = tu.linear_warm_start_objective(bryson, train)
        lin = tu.optimize(
            tu.Problem(lin_space, start, lin_obj),
            optax.lbfgs(),
            steps=args.linear_steps,
            progress=True,
            patience=10**6,
            gradient=tu.Reverse(),
        )
        wall = time.perf_counter() - t
        params = space.params({**space.initial, **{k: lin.gains[k] for k in lin_space.names}})
        stage1 = dict(
            used=True,
            wall=wall,
            evaluations=wall / t_eval,
            linear_cost=(lin.initial_cost, lin.cost),
            simulation_cost=tu.evaluate(prob, space.gains(params)),
        )
        print(
            f"stage 1 (linear, L-BFGS): cost {lin.initial_cost:.4g} -> {lin.cost:.4g} in "
            f"{wall:.0f} s = {stage1['evaluations']:.0f} simulation evaluations; simulation "
            f"objective there {stage1['simulation_cost']:.4f}",
            flush=True,
        )

    if args.init is not None:
        if args.warm_start:
            raise SystemExit("tune_schedule: give --init or --warm-start, not both.")
        params = space.params({**space.initial, **_read_gains(args.init, space.names)})
        print(f"stage 2 starts from {args.init}", flush=True)

    # stage 2: through the simulations, one leg per (power, steps)
    t = time.perf_counter()
    opt = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(args.lr))
    legs = []
    for k, (power, n) in enumerate(zip(args.worst_run_power, args.steps)):
        leg_prob = prob if k == 0 else tu.Problem(space, start, _with_power(obj, power))
        res = tu.optimize(leg_prob, opt, steps=n, params=params, patience=10**6, gradient=gradient)
        params = space.params(res.gains)
        legs.append(res)
        if len(args.steps) > 1:
            print(
                f"  leg {k + 1}: power mean p = {power:g}, {n} steps: cost {res.initial_cost:.4f} "
                f"-> {res.cost:.4f}",
                flush=True,
            )
    res = _joined(legs)
    wall2 = time.perf_counter() - t
    print(
        f"stage 2 (simulation, Adam): cost {res.initial_cost:.4f} -> {res.cost:.4f} in "
        f"{wall2:.0f} s ({res.n_evals} gradients = {res.n_evals * ratio:.0f} evaluations)",
        flush=True,
    )
    tuned = res.ctrl
    tuned.save(os.path.join(args.out, "schedule.json"))
    res.save(args.out, space)

    # validation: full runs, hard saturation, held-out vehicles
    t = time.perf_counter()
    rows = {"Bryson schedule": bryson, "Bryson + anti-windup (start)": start}
    if stage1["used"]:
        rows["after stage 1 (linear)"] = space.apply_fn(start, space.gains(params))
    rows["after stage 2 (simulation)"] = tuned
    val = {name: tu.validate(c, runs, held) for name, c in rows.items()}
    print(
        f"\nvalidation ({n_held} held-out vehicles, hard saturation): {time.perf_counter() - t:.0f} s"
    )
    base = val["Bryson schedule"]
    for name, v in val.items():
        print(f"\n{name}: {v.total_departures} departures")
        print(v)
        if name != "Bryson schedule":
            r = v.ratio_to(base)
            print("  normalised error / Bryson's:", " ".join(f"{x:.2f}" for x in r))
    out = dict(
        options={k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(args).items()},
        n_params=n_par,
        steps=sum(args.steps),
        ratio=ratio,
        t_eval=t_eval,
        stage1=stage1,
        stage2=dict(
            wall=wall2,
            initial=res.initial_cost,
            best=res.cost,
            evaluations=res.n_evals * ratio,
            legs=[
                dict(power=p_, steps=n_, initial=r.initial_cost, best=r.cost)
                for p_, n_, r in zip(args.worst_run_power, args.steps, legs)
            ],
        ),
        scales=scales,
        validation={k: v.as_dict() for k, v in val.items()},
        wall=time.perf_counter() - t_all,
    )
    with open(os.path.join(args.out, "validation.json"), "w") as f:
        json.dump(out, f, indent=1)
    _plots(args.out, res, val, runs)
    print(
        f"\ntotal {out['wall'] / 60:.1f} min; wrote {args.out}/schedule.json, gains.json, "
        "history.csv, validation.json, convergence.png, validation.png"
    )
    return 0


def _with_power(obj, power):
    """The envelope objective ``obj`` with its runs aggregated by the power mean ``power``."""
    import equinox as eqx

    from hsvjax import tuning as tu

    return eqx.tree_at(lambda o: o.over_runs, obj, tu.PowerMean(power))


def _joined(legs):
    """One result of the continuation's legs: the last leg's best, the first leg's start, the
    histories end to end (each leg's costs at its own power mean), the evaluations summed."""
    import dataclasses

    from hsvjax import tuning as tu

    last = legs[-1]
    history = tu.History(
        **{
            f.name: sum((getattr(r.history, f.name) for r in legs), [])
            for f in dataclasses.fields(tu.History)
        }
    )
    return dataclasses.replace(
        last,
        initial_cost=legs[0].initial_cost,
        initial_gains_cost=legs[0].initial_gains_cost,
        history=history,
        n_evals=sum(r.n_evals for r in legs),
        wall=sum(r.wall for r in legs),
        n_bad_gradients=sum(r.n_bad_gradients for r in legs),
    )


def _read_gains(path, names):
    """The gains of an earlier run's ``gains.json`` (``TuningResult.save``), checked against the
    space's names."""
    import numpy as np

    try:
        with open(path) as f:
            gains = json.load(f)["gains"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise SystemExit(
            f"tune_schedule: --init {path}: not the gains.json of an earlier run ({err!r})."
        ) from None
    missing = [n for n in names if n not in gains]
    if missing:
        raise SystemExit(
            f"tune_schedule: --init {path} lacks the gains {missing}; give the gains.json of a "
            "run with the same --fixed-anti-windup setting."
        )
    return {n: np.asarray(gains[n], dtype=float) for n in names}


def _plots(out, res, val, runs):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(res.history.cost, lw=1, label="cost")
    ax.plot(res.history.best_cost, lw=1.5, label="best so far (of its leg)")
    ax.set_xlabel("Adam step (through the simulations)")
    ax.set_ylabel("training objective")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(os.path.join(out, "convergence.png"), dpi=110)
    plt.close(fig)

    names = list(runs)
    fig, ax = plt.subplots(figsize=(10, 4))
    w = 0.8 / len(val)
    for i, (label, v) in enumerate(val.items()):
        x = np.arange(len(names)) + (i - (len(val) - 1) / 2) * w
        y = np.where(np.isfinite(v.normalised), v.normalised, 0.0)
        bars = ax.bar(x, y, w, label=label)
        for xb, dep, fin in zip(x, v.departures, np.isfinite(v.normalised)):
            if dep:
                ax.text(xb, 0.02, f"{dep}×", ha="center", va="bottom", fontsize=7, rotation=90)
            if not fin:
                bars[0].axes.plot(xb, 0.0, "kx")
    ax.set_xticks(np.arange(len(names)), names, rotation=20, fontsize=8)
    ax.set_ylabel("normalised RMS error (10 ft/s, 1° count 1)")
    ax.set_title("held-out vehicles, hard saturation (× marks: every vehicle departs)")
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(os.path.join(out, "validation.png"), dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
