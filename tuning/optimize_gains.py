"""Tune a controller's gains by gradient on a closed-loop simulation cost (or the thesis' Lyapunov
criterion), robustly over a Monte Carlo ensemble of perturbed vehicles.

    python3 tuning/optimize_gains.py                       # default: new hierarchical law on the γ step
    python3 tuning/optimize_gains.py --controller original --objective cvar --ensemble 8
    python3 tuning/optimize_gains.py --controller feedback_linearization --scenario parker_climb --duration 100
    python3 tuning/optimize_gains.py --controller backstepping --duration 60 --objective nominal
    python3 tuning/optimize_gains.py --controller output_feedback --duration 30 --objective nominal
    python3 tuning/optimize_gains.py --controller original --objective lyapunov --steps 100 --starts 50

Prints progress and the before/after cost, and writes to ``--out`` (default ``out/tuning``):
``gains.json`` (before and after), ``history.csv`` (cost, gradient norm, gains, wall time per
iteration), ``convergence.png`` and ``before_after.png`` (time histories of the scenario on the
nominal vehicle with hard saturation, before and after).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

import hsvjax as hj
from hsvjax import tuning as tu
from hsvjax.controllers import (
    OUTPUT_FEEDBACK_GAIN_BOUNDS,
    AdaptiveBackstepping,
    FeedbackLinearization,
    Hierarchical,
    OutputFeedbackDSC,
)
from hsvjax.controllers import with_gains as output_feedback_gains
from hsvjax.controllers.adaptive_backstepping import GAIN_BOUNDS as BACKSTEPPING_BOUNDS
from hsvjax.controllers.adaptive_backstepping import with_gains as backstepping_gains


def build(args, veh):
    """(controller, gain space, scenario) for the command line."""
    if args.controller in ("new", "original"):
        scenario = hj.scenarios.get(args.scenario or "fpa_step")
        ctrl = Hierarchical.new(veh) if args.controller == "new" else Hierarchical.original(veh)
        bounds = tu.HIERARCHICAL_RANGES if args.objective == "lyapunov" else tu.HIERARCHICAL_WIDE
        space = tu.hierarchical_space(ctrl, bounds=bounds)
    elif args.controller == "feedback_linearization":
        scenario = hj.scenarios.get(args.scenario or "parker_climb")
        ctrl = FeedbackLinearization.parker2007(veh)
        space = tu.feedback_linearization_space(veh)
    elif args.controller == "backstepping":
        scenario = hj.scenarios.get(args.scenario or "altitude_profile")
        ctrl = AdaptiveBackstepping.sun(hj.scenarios.altitude_profile_vehicle(veh))
        space = tu.GainSpace(ctrl.gains.as_dict(), BACKSTEPPING_BOUNDS, backstepping_gains)
    elif args.controller == "output_feedback":
        scenario = hj.scenarios.get(args.scenario or "climb_output_feedback")
        ctrl = OutputFeedbackDSC.hou2015(veh, scenario=scenario)
        space = tu.GainSpace(
            ctrl.tunable_gains(), OUTPUT_FEEDBACK_GAIN_BOUNDS, output_feedback_gains
        )
    else:
        raise SystemExit(
            f"unknown controller {args.controller!r}; choose new, original, feedback_linearization, "
            "backstepping or output_feedback."
        )
    if args.duration:
        scenario = scenario.with_duration(
            args.duration,
            n_save=int(round(args.duration / scenario.duration * (scenario.n_save - 1))) + 1,
        )
    return ctrl, space, scenario


def objective(args, veh, scenario, key):
    """(training objective, held-out objective or None)."""
    if args.objective == "lyapunov":
        if args.controller == "feedback_linearization":
            raise SystemExit(
                "the Lyapunov criterion is the hierarchical laws', for --controller new/original."
            )
        grid = tu.condition_grid(veh, n=3)
        return tu.LyapunovObjective(veh, grid), None
    cost = tu.SimulationCost(scenario)
    if args.objective == "nominal" or args.ensemble <= 1:
        return tu.Nominal(cost, veh), None
    model = hj.uncertainty.scale_model(rel=args.rel)  # m, Iyy, CM_alpha, CL_alpha, CL_de, CD_0
    train = model.sample_vehicles(veh, jax.random.fold_in(key, 1), args.ensemble)
    held = model.sample_vehicles(veh, jax.random.fold_in(key, 2), max(2 * args.ensemble, 8))
    risk = tu.CVaR(args.beta) if args.objective == "cvar" else tu.Mean()
    # Train with smooth saturation (useful gradients); validate on the plant the user flies: hard
    # saturation, so the held-out cost is free of smooth-saturation artefacts.
    hard = tu.SimulationCost(scenario, saturation="hard")
    return tu.Ensemble(cost, train, risk=risk), tu.Ensemble(hard, held, risk=risk)


def summary_numbers(res: hj.Simulation, scenario):
    v = np.asarray(res.valid)
    out = dict(result=hj.SimResult[res.result] or "successful", t_end=float(res.t_end))
    if scenario.name.startswith("fpa_step"):
        out.update(
            gamma_end_deg=float(np.degrees(np.asarray(res.gamma)[v][-1])),
            alpha_peak_deg=float(np.degrees(np.asarray(res.x.alpha)[v].max())),
            de_peak_deg=float(np.degrees(np.abs(np.asarray(res.u.delta_e)[v]).max())),
            Phi_min=float(np.asarray(res.u.Phi)[v].min()),
            Phi_max=float(np.asarray(res.u.Phi)[v].max()),
        )
    else:
        out.update(
            V_err_max=float(np.abs(np.asarray(res.x.V - res.ref.V)[v]).max()),
            gamma_err_max_deg=float(
                np.degrees(np.abs(np.asarray(res.gamma - res.ref.gamma)[v]).max())
            ),
        )
    return out


def print_flight_path_response(veh, scenario, before, after, report):
    """dgamma_dot/dalpha at the start trim and the flight-path time constant 1/(K2 dgamma_dot/dalpha)
    before and after (how fast this vehicle can turn its flight path, and what K2 asks of it)."""
    tp = hj.trim(veh, scenario.condition)
    zg = float(hj.flight_path_response(veh, tp).dgamma_dot_dalpha)
    tau = {
        lab: float(hj.flight_path_response(veh, tp, float(g["K2"])).time_constant)
        for lab, g in (("before", before), ("after", after))
    }
    print(
        f"  dgamma_dot/dalpha at the start trim: {zg:.4f} 1/s; flight-path time constant "
        f"1/(K2 dgamma_dot/dalpha): {tau['before']:.1f} s before, {tau['after']:.1f} s after"
    )
    g0, g1 = report["nominal_before"]["gamma_end_deg"], report["nominal_after"]["gamma_end_deg"]
    print(
        f"  gamma at {scenario.duration:g} s (1 deg commanded): {g0:.3f} deg before, {g1:.3f} deg after"
    )
    report.update(dgamma_dot_dalpha=zg, gamma_time_constant_s=tau)


def plot_before_after(before, after, scenario, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [
        (
            "γ (deg)",
            lambda r: np.degrees(np.asarray(r.gamma)),
            lambda r: np.degrees(np.asarray(r.ref.gamma)),
        ),
        ("Mach", lambda r: np.asarray(r.mach), lambda r: np.asarray(r.ref.mach)),
        ("V (ft/s)", lambda r: np.asarray(r.x.V), lambda r: np.asarray(r.ref.V)),
        ("α (deg)", lambda r: np.degrees(np.asarray(r.x.alpha)), None),
        ("δe actual (deg)", lambda r: np.degrees(np.asarray(r.u.delta_e)), None),
        ("Φ actual", lambda r: np.asarray(r.u.Phi), None),
    ]
    if scenario.name == "fpa_step":
        panels.pop(2)
        panels.insert(3, ("Q (deg/s)", lambda r: np.degrees(np.asarray(r.x.Q)), None))
    fig, axes = plt.subplots(2, 3, figsize=(13, 6.5), sharex=True)
    for (name, f, fr), ax in zip(panels, axes.flat):
        for r, lab, c in ((before, "before", "C3"), (after, "after", "C0")):
            v = np.asarray(r.valid)
            ax.plot(np.asarray(r.ts), np.where(v, f(r), np.nan), color=c, label=lab)
        if fr is not None:
            ax.plot(np.asarray(after.ts), fr(after), "k--", lw=0.8, label="reference")
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("t (s)")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(f"{scenario.name}: nominal vehicle, hard saturation, before and after tuning")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_convergence(result, path, n_starts=0):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    h = result.history
    ax.plot(np.arange(len(h.cost)), h.cost, ".", color="0.6", label="cost per evaluation")
    ax.plot(np.arange(len(h.cost)), h.best_cost, "-", color="C0", label="best so far")
    if n_starts:
        ax.axvline(n_starts - 0.5, color="0.3", ls=":", label="random starts | gradient steps")
    ax.set_xlabel("evaluation")
    ax.set_ylabel("cost")
    ax.set_yscale("log" if min(h.cost) > 0 else "linear")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--controller",
        default="new",
        help="new | original (the thesis' hierarchical laws) | feedback_linearization (Parker et al."
        " 2007; c1 is accepted too) | backstepping (Sun et al.'s adaptive backstepping, altitude_profile)"
        " | output_feedback (Hou et al. 2015's output-feedback DSC, climb_output_feedback)",
    )
    p.add_argument(
        "--scenario",
        default=None,
        help="fpa_step (default for new/original) | parker_climb (feedback_linearization)",
    )
    p.add_argument("--duration", type=float, default=None, help="shorten/lengthen the scenario (s)")
    p.add_argument("--objective", default="mean", help="mean | cvar | nominal | lyapunov")
    p.add_argument("--ensemble", type=int, default=3, help="number of perturbed training vehicles")
    p.add_argument(
        "--rel",
        type=float,
        default=0.05,
        help="perturbation (fraction) of m, Iyy, CM_alpha, CL_alpha, CL_de, CD_0",
    )
    p.add_argument("--beta", type=float, default=0.75, help="CVaR level")
    p.add_argument("--steps", type=int, default=60, help="optimiser iterations (the budget)")
    p.add_argument(
        "--starts", type=int, default=0, help="random starting samples before the gradient steps"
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
        "--lr", type=float, default=0.15, help="Adam learning rate (unconstrained parameters)"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="out/tuning")
    p.add_argument("--no-progress", action="store_true")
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
    args = p.parse_args(argv)

    if not args.xla_default_emitters and args.ensemble <= 32:
        hj.prefer_compile_speed()  # before the first computation (XLA reads its flags once)
    if not args.xla_threads:
        hj.prefer_single_thread()
    if not args.no_native_loops:
        hj.prefer_native_loops()
    hj.enable_x64()
    hj.enable_compilation_cache(
        os.environ.get(
            "JAX_COMPILATION_CACHE_DIR", os.path.join(os.path.dirname(__file__), "..", ".jax_cache")
        )
    )

    if args.controller == "c1":  # the earlier name
        args.controller = "feedback_linearization"
    key = jax.random.key(args.seed)
    preset = "parker2007" if args.controller == "feedback_linearization" else "three_mode"
    veh = hj.presets.get(preset)
    ctrl, space, scenario = build(args, veh)
    obj, held = objective(args, veh, scenario, key)
    problem = tu.Problem(space, ctrl, obj)
    print(
        f"Tuning {args.controller} on {scenario.name} ({scenario.duration:g} s, {preset}); objective "
        f"{args.objective}"
        + (f" over {args.ensemble} vehicles (±{100 * args.rel:g} %)" if held is not None else "")
        + f"; free gains {', '.join(space.free)}; {args.method}, {args.steps} steps.",
        flush=True,
    )

    t0 = time.perf_counter()
    optimizer = tu.default_optimizer(args.lr) if args.method == "adam" else optax.lbfgs()
    gradient = dict(auto=tu.Auto(), forward=tu.Forward(), reverse=tu.Auto(max_forward=0))[
        args.gradient
    ]
    res = tu.optimize(
        problem,
        optimizer,
        steps=args.steps,
        key=key,
        starts=args.starts,
        progress=not args.no_progress,
        gradient=gradient,
    )
    wall = time.perf_counter() - t0
    before = {k: np.asarray(v) for k, v in space.initial.items()}
    print(
        f"\ncost {res.initial_cost:.5g} (starting gains) -> {res.cost:.5g} (tuned) in {len(res.history.cost)} "
        f"evaluations, {wall:.0f} s (stopped: {res.stopped})"
    )
    fmt = lambda g: ", ".join(
        f"{k}={np.array2string(np.asarray(v), precision=4)}" for k, v in g.items()
    )
    print("  before:", fmt(before))
    print("  after: ", fmt(res.gains))
    report = dict(
        controller=args.controller,
        scenario=scenario.name,
        duration=scenario.duration,
        objective=args.objective,
        ensemble=args.ensemble,
        rel=args.rel,
        beta=args.beta,
        seed=args.seed,
        method=args.method,
        steps=args.steps,
        cost_before=res.initial_cost,
        cost_after=res.cost,
        wall_s=wall,
        gains_before={k: v.tolist() for k, v in before.items()},
        gains_after={k: np.asarray(v).tolist() for k, v in res.gains.items()},
    )
    if held is not None:
        hp = tu.Problem(space, ctrl, held)
        hb, ha = tu.evaluate(hp, before), tu.evaluate(hp, res.gains)
        n_held = held.vehicles.m.shape[0]
        print(
            f"  held-out ensemble ({n_held} vehicles, hard saturation): cost {hb:.5g} -> {ha:.5g}"
        )
        report.update(heldout_before=hb, heldout_after=ha)
        for lab, g in (("before", before), ("after", res.gains)):
            c = space.apply_fn(ctrl, {k: jnp.asarray(v) for k, v in g.items()})
            ens = hj.simulate_ensemble(held.vehicles, c, scenario)  # hard saturation
            ok = np.asarray(ens.ok)
            report[f"heldout_departed_{lab}"] = int((~ok).sum())
            print(
                f"    {lab}: {int((~ok).sum())} of {n_held} held-out vehicles depart (hard saturation)"
            )
    if args.objective == "lyapunov":
        for lab, g in (("before", before), ("after", res.gains)):
            c = obj.report(space.apply_fn(ctrl, {k: jnp.asarray(v) for k, v in g.items()}))
            print(
                f"  criterion {lab}: mean V' = {float(c.mean):.4g}, violations {int(c.violations)} "
                f"(V'>=0 {int(c.n_vdot)}, |de|>20 deg {int(c.n_delta_e)}, alpha_r>10 deg {int(c.n_alpha_r)})"
            )
    else:
        sims = {}
        for lab, g in (("before", before), ("after", res.gains)):
            c = space.apply_fn(ctrl, {k: jnp.asarray(v) for k, v in g.items()})
            sims[lab] = hj.simulate(veh, c, scenario)  # hard saturation, nominal vehicle
            n = summary_numbers(sims[lab], scenario)
            report[f"nominal_{lab}"] = n
            print(
                f"  nominal vehicle, hard saturation, {lab}: "
                + ", ".join(
                    f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in n.items()
                )
            )
        if args.controller == "new":
            print_flight_path_response(veh, scenario, before, res.gains, report)
    os.makedirs(args.out, exist_ok=True)
    res.save(args.out)
    with open(os.path.join(args.out, "report.json"), "w") as f:
        json.dump(report, f, indent=2)
    plot_convergence(res, os.path.join(args.out, "convergence.png"), args.starts)
    if args.objective != "lyapunov":
        plot_before_after(
            sims["before"], sims["after"], scenario, os.path.join(args.out, "before_after.png")
        )
    print(
        f"\nwrote {args.out}/gains.json, history.csv, report.json, convergence.png"
        + ("" if args.objective == "lyapunov" else ", before_after.png")
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
