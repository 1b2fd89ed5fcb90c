"""Gradient (Adam) against random search and CMA-ES on gain-scheduled LQI problems of growing size.

    python3 tuning/compare_optimizers.py                  # sizes 4, 30, 100; 3 seeds
    python3 tuning/compare_optimizers.py --small          # a quick look (smaller budgets, 2 seeds)
    python3 tuning/compare_optimizers.py --sizes 30 --seeds 5 --budget-scale 2

The problem: a :class:`hsvjax.controllers.ScheduledLQI` on the Parker et al. 2007 vehicle, designed
at 1, 6 or 20 (Mach, qbar) design points over the climb's envelope (Mach 7.8 to 10.4, qbar 900 to
2100 psf), its Riccati weights tuned per point through :func:`hsvjax.tuning.scheduled_lqi_space`:
4 parameters (one point, integral and command weights), 30 (6 points x 5) and 100 (20 points x 5).
The objective is :func:`hsvjax.tuning.linear_envelope_objective`: unit steps in V and gamma at 9
evaluation points of the envelope on a training ensemble of perturbed vehicles (+-5 % on mass,
inertia and the main aerodynamic coefficients; fresh per seed), each vehicle linearized at its own
trim and closed with the schedule interpolated at that point. Costs in closed form (Lyapunov), no
simulation -- the point is how the optimisers scale with the number of gains.

Budget in evaluation equivalents: a random sample or a CMA-ES candidate is one evaluation; a
gradient step is charged the cost of the jitted ``value_and_grad`` over the jitted evaluation,
measured before the runs as the median ratio of 15 alternating timings (load from other jobs slows
both members of a pair alike; in-run wall times on a shared machine did not stay comparable). The best gains within the budget of every run are
validated on one held-out ensemble. CMA-ES is the ``cma`` package (``pip install cma``), run on the
same unconstrained parameters the gradient moves (``sigma0`` 1 on the logits). Writes
``results.json``, ``table.md`` and ``convergence.png`` to ``--out`` (default ``out/compare_optimizers``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

import hsvjax as hj
from hsvjax import tuning as tu
from hsvjax.controllers import MachQbar, NormalizedRBF, ScheduledLQI

SIZES = (4, 30, 100)
METHODS = ("gradient", "l-bfgs", "random", "cma-es")
GRADIENT_METHODS = ("gradient", "l-bfgs")
LABELS = {"gradient": "Adam", "l-bfgs": "L-BFGS", "random": "random search", "cma-es": "CMA-ES"}
BUDGET = {4: 150, 30: 300, 100: 400}
#: reverse mode at every size: on this objective a forward-mode gradient of even 4 parameters
#: costs about 17 evaluations (the Riccati polish is differentiated per direction), reverse about 2.
GRADIENT = tu.Reverse()


def design_conditions(size):
    """Design points and the free Q states for a problem size."""
    if size == 4:
        return [hj.FlightCondition(mach=9.0, qbar=1500.0)], ()
    if size == 30:
        return [
            hj.FlightCondition(mach=m, qbar=q) for m in (8.0, 9.0, 10.0) for q in (1000.0, 2000.0)
        ], ("V",)
    if size == 100:
        return [
            hj.FlightCondition(mach=m, qbar=q)
            for m in np.linspace(7.8, 10.4, 5)
            for q in (900.0, 1300.0, 1700.0, 2100.0)
        ], ("V",)
    raise SystemExit(f"unknown size {size}; choose from {SIZES}.")


#: (Mach, qbar) of the linear objective's evaluation points (FlightConditions are built when used:
#: building arrays at import would start JAX's backend before the XLA settings of the simulation
#: mode could be made)
EVAL_POINTS = [(m, q) for m in (7.9, 9.0, 10.2) for q in (950.0, 1500.0, 2050.0)]


class Setup:
    """Shared data: the design vehicle, the controllers per size and the linear models of the
    ensembles (the same evaluation points and state ordering serve every size)."""

    def __init__(self, args):
        self.veh = hj.presets.parker2007()
        self.model = hj.uncertainty.scale_model(rel=0.05)
        self.sched = MachQbar(centre=(9.0, 1500.0), scale=(1.0, 500.0))
        self.interp = NormalizedRBF(width=0.5)
        self.ctrls = {}
        self.args = args
        self._objs = {}

    def ctrl(self, size):
        if size not in self.ctrls:
            conds, states = design_conditions(size)
            c = ScheduledLQI.design(
                self.veh, conds, scheduling=self.sched, interpolation=self.interp
            )
            self.ctrls[size] = (c, tu.scheduled_lqi_space(c, states=states))
        return self.ctrls[size]

    def objective(self, which):
        if which not in self._objs:
            c, _ = self.ctrl(4)
            if which == "held-out":
                vehs = self.model.sample_vehicles(
                    self.veh, jax.random.key(10_000), self.args.held_out
                )
            else:
                vehs = self.model.sample_vehicles(
                    self.veh, jax.random.fold_in(jax.random.key(which), 1), self.args.ensemble
                )
            self._objs[which] = tu.linear_envelope_objective(
                c, vehs, [hj.FlightCondition(mach=m, qbar=q) for m, q in EVAL_POINTS]
            )
        return self._objs[which]

    def problems(self, size, seed):
        c, space = self.ctrl(size)
        return (
            tu.Problem(space, c, self.objective(seed)),
            tu.Problem(space, c, self.objective("held-out")),
        )


def flat(params, names):
    return np.concatenate([np.ravel(np.asarray(params[k])) for k in names])


def unflat(x, template, names):
    out, i = {}, 0
    for k in names:
        n = int(np.size(template[k]))
        out[k] = jnp.asarray(x[i : i + n]).reshape(np.shape(template[k]))
        i += n
    return out


def cma_es(prob, budget, seed, loss, sigma0=1.0):
    """CMA-ES on the unconstrained parameters; returns (history costs, best-so-far, gains list, wall)."""
    return _cma_from(prob, prob.space.params(), budget, seed, loss, sigma0)


def _trace(units, result, wall):
    """(units, costs, best-so-far, wall, gains list) of a tuning or random-search run."""
    h = result.history
    return units, np.asarray(h.cost), np.asarray(h.best_cost), wall, h.gains


def best_at(units, best, frac_budget):
    ok = units <= frac_budget + 1e-9
    return float(np.min(best[ok])) if np.any(ok) else float("nan")


def run_size(setup, size, args):
    prob0, _ = setup.problems(size, 0)
    arrays, static = eqx.partition(prob0, eqx.is_array)
    loss_j = eqx.filter_jit(lambda p, a: eqx.combine(a, static).loss(p))
    p0 = prob0.space.params()
    t_fwd, ratio = tu.gradient_cost_ratio(prob0, gradient=GRADIENT)
    opt = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(args.lr))
    budget = int(round(args.budget_scale * BUDGET[size]))
    # every gradient step is charged `ratio` evaluations, so the budget holds budget / ratio steps
    steps = max(2, math.ceil(budget / ratio))
    n_par = sum(int(np.size(v)) for v in p0.values())
    print(
        f"\n== size {size} ({n_par} free parameters, {prob0.ctrl.n_points} design points): one evaluation "
        f"{t_fwd:.3g} s, one gradient step {ratio:.2f} evaluations; budget {budget} evaluations",
        flush=True,
    )
    runs = []
    for seed in range(args.seed_offset, args.seed_offset + args.seeds):
        prob, val = setup.problems(size, seed)
        arrays = eqx.partition(prob, eqx.is_array)[0]
        loss = lambda p: loss_j(p, arrays)
        key = jax.random.key(100 + seed)
        row = dict(seed=seed)
        # random search
        t = time.perf_counter()
        rs = tu.random_search(prob, budget, key, batch=1, progress=False)
        t_rs = time.perf_counter() - t
        # gradient
        t = time.perf_counter()
        gd = tu.optimize(
            prob, opt, steps=steps, key=key, progress=False, patience=10**6, gradient=GRADIENT
        )
        t_gd = time.perf_counter() - t
        u_gd = ratio * np.arange(1, len(gd.history.cost) + 1, dtype=float)
        # L-BFGS (optax's, zoom line search): charged `ratio` per value-and-gradient evaluation
        # its line search makes
        if args.lbfgs:
            t = time.perf_counter()
            lb = tu.optimize(
                prob,
                optax.lbfgs(),
                steps=steps,
                key=key,
                progress=False,
                patience=10**6,
                gradient=GRADIENT,
            )
            t_lb = time.perf_counter() - t
            u_lb = ratio * np.cumsum(np.asarray(lb.history.evals, dtype=float))
        # CMA-ES
        if not args.no_cma:
            c_costs, c_best, c_x, t_cm = cma_es(prob, budget, seed, loss, args.sigma0)
        for name in METHODS:
            if name == "random":
                u, costs, b, wall, gl = _trace(np.arange(1, budget + 1, dtype=float), rs, t_rs)
            elif name == "gradient":
                u, costs, b, wall, gl = _trace(u_gd, gd, t_gd)
            elif name == "l-bfgs":
                if not args.lbfgs:
                    continue
                u, costs, b, wall, gl = _trace(u_lb, lb, t_lb)
            else:
                if args.no_cma:
                    continue
                u, costs, b, wall = (
                    np.arange(1, len(c_costs) + 1, dtype=float),
                    np.asarray(c_costs),
                    np.asarray(c_best),
                    t_cm,
                )
                gl = c_x  # the gains of every candidate
            c_in = np.where(u <= budget + 1e-9, costs, np.inf)
            i = int(np.argmin(c_in))
            gains = gl[i]
            gains = {k: np.asarray(v) for k, v in gains.items()}
            row[name] = dict(
                units=u.tolist(),
                best=b.tolist(),
                wall=wall * min(1.0, budget / max(u[-1], 1e-9)),
                best_10=best_at(u, b, 0.1 * budget),
                best_50=best_at(u, b, 0.5 * budget),
                best_100=best_at(u, b, budget),
                validated=tu.evaluate(val, gains),
                gains={k: v.tolist() for k, v in gains.items()},
            )
        msg = " | ".join(
            f"{m} {row[m]['best_10']:.4g}/{row[m]['best_50']:.4g}/{row[m]['best_100']:.4g} "
            f"(val {row[m]['validated']:.4g}, {row[m]['wall']:.0f} s)"
            for m in METHODS
            if m in row
        )
        print(f"  seed {seed}: best @10/50/100 %: {msg}", flush=True)
        runs.append(row)
    g0 = {k: np.asarray(v) for k, v in prob0.space.initial.items()}
    return dict(
        size=size,
        n_params=n_par,
        n_points=prob0.ctrl.n_points,
        budget=budget,
        ratio=ratio,
        t_fwd=t_fwd,
        steps=steps,
        initial=tu.evaluate(prob0, g0),
        initial_validated=tu.evaluate(setup.problems(size, 0)[1], g0),
        runs=runs,
    )


def budget_to_reach(run, target, budget):
    """The fraction of the budget a run used before its best cost reached ``target`` (inf: never)."""
    u, b = np.asarray(run["units"]), np.asarray(run["best"])
    hit = np.nonzero((b <= target) & (u <= budget + 1e-9))[0]
    return float(u[hit[0]] / budget) if hit.size else float("inf")


def table(results):
    lines = [
        "| parameters | method | best @10 % | best @50 % | best @100 % | validated (held-out) | wall (s) | "
        "@10 % ≤ best black-box @100 %? | budget needed to match it |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        med = lambda m, k: statistics.median(run[m][k] for run in r["runs"])
        present = [m for m in METHODS if m in r["runs"][0]]
        others = [m for m in present if m not in GRADIENT_METHODS]
        for m in present:
            check = " |"
            if m in GRADIENT_METHODS and others:
                ref = min(med(o, "best_100") for o in others)
                ref_v = min(med(o, "validated") for o in others)
                check = (
                    f"{'yes' if med(m, 'best_10') <= ref else 'no'} (training); "
                    f"{'yes' if med(m, 'validated') <= ref_v else 'no'} (validated @100 %)"
                )
                need = statistics.median(
                    budget_to_reach(run[m], ref, r["budget"]) for run in r["runs"]
                )
                check += f" | {'never' if not np.isfinite(need) else f'{100 * need:.0f} %'}"
            vals = [run[m]["validated"] for run in r["runs"]]
            lines.append(
                f"| {r['n_params']} | {LABELS[m]} | {med(m, 'best_10'):.4g} | {med(m, 'best_50'):.4g} | "
                f"{med(m, 'best_100'):.4g} | {med(m, 'validated'):.4g} ({min(vals):.4g}–{max(vals):.4g}) | "
                f"{med(m, 'wall'):.0f} | {check} |"
            )
        lines.append(
            f"| {r['n_params']} | untuned (Bryson) | {r['initial']:.4g} | | | {r['initial_validated']:.4g} | | | |"
        )
    return "\n".join(lines)


def plot(results, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(results), figsize=(5 * len(results), 4), squeeze=False)
    for ax, r in zip(axes[0], results):
        for m, c in (("random", "C3"), ("gradient", "C0"), ("l-bfgs", "C1"), ("cma-es", "C2")):
            if m not in r["runs"][0]:
                continue
            runs = [(run[m]["units"], run[m]["best"]) for run in r["runs"]]
            hj.plotting.budget_curve(ax, runs, r["budget"], color=c, label=LABELS[m])
        ax.axhline(r["initial"], color="0.4", ls=":", label="Bryson weights")
        ax.axvline(0.1 * r["budget"], color="0.7", lw=0.8)
        ax.set_title(f"{r['n_params']} parameters ({r['n_points']} design points)")
        ax.set_xlabel("budget used (objective-evaluation equivalents)")
        ax.set_ylabel("best training cost so far")
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", default=",".join(map(str, SIZES)))
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--budget-scale", type=float, default=1.0)
    p.add_argument("--ensemble", type=int, default=2, help="training vehicles per seed")
    p.add_argument("--held-out", type=int, default=6, help="held-out validation vehicles")
    p.add_argument(
        "--lr", type=float, default=0.1, help="Adam learning rate (unconstrained parameters)"
    )
    p.add_argument(
        "--sigma0", type=float, default=1.0, help="CMA-ES initial step (unconstrained parameters)"
    )
    p.add_argument(
        "--seed-offset", type=int, default=0, help="first seed (training ensembles, keys)"
    )
    p.add_argument("--no-lbfgs", dest="lbfgs", action="store_false", help="skip the L-BFGS runs")
    p.add_argument("--small", action="store_true", help="budgets x0.3, 2 seeds (a quick look)")
    p.add_argument(
        "--no-cma", action="store_true", help="skip CMA-ES (when the cma package is missing)"
    )
    p.add_argument(
        "--objective",
        choices=("linear", "simulation"),
        default="linear",
        help="linear: the closed-form envelope objective at 4, 30, 100 parameters; simulation: "
        "the nonlinear envelope runs (hj.tuning.envelope_objective) at 4 and 30 parameters",
    )
    p.add_argument("--sim-lr", type=float, default=0.05, help="simulation: Adam learning rate")
    p.add_argument(
        "--warm-steps",
        type=int,
        default=40,
        help="simulation: L-BFGS steps of the linear warm start",
    )
    p.add_argument(
        "--train-climb",
        type=float,
        default=200.0,
        help="simulation: seconds of the climb in the training runs",
    )
    p.add_argument(
        "--fixed-anti-windup",
        dest="tune_anti_windup",
        action="store_false",
        help="simulation: keep the anti-windup rate at 1/s in the 30-weight case (30 parameters "
        "instead of 31, as tuning/tune_schedule.py --fixed-anti-windup)",
    )
    p.add_argument(
        "--worst-run-power",
        type=float,
        default=4.0,
        help="simulation: the power mean's exponent over the runs (hj.tuning.PowerMean), in "
        "training and validation; 1 is the mean",
    )
    p.add_argument(
        "--methods",
        type=lambda t: tuple(t.split(",")),
        default=SIM_METHODS,
        help=f"simulation: the methods, from {','.join(SIM_METHODS)}",
    )
    p.add_argument(
        "--merge",
        nargs="+",
        default=None,
        metavar="RESULTS_JSON",
        help="simulation: merge the seeds of several runs' results.json (e.g. seeds run in "
        "parallel processes) into --out, and print the table",
    )
    p.add_argument("--out", default=None, help="default out/compare_optimizers[_simulation]")
    args = p.parse_args(argv)
    if args.out is None:
        suffix = "" if args.objective == "linear" else "_simulation"
        args.out = f"out/compare_optimizers{suffix}"
    if args.objective == "simulation":
        bad = [m for m in args.methods if m not in SIM_METHODS]
        if bad:
            p.error(f"--methods: unknown {bad}; choose from {','.join(SIM_METHODS)}")
        if args.merge:
            return simulation_merge(args)
        return simulation_main(args)
    if args.small:
        args.budget_scale, args.seeds = 0.3 * args.budget_scale, min(args.seeds, 2)
    if not args.no_cma:
        try:
            import cma  # noqa: F401
        except ImportError:
            raise SystemExit(
                "CMA-ES needs the cma package: pip install cma (or pass --no-cma)."
            ) from None
    hj.prefer_sequential_scheduler()  # before the first computation
    hj.enable_x64()
    os.makedirs(args.out, exist_ok=True)
    setup = Setup(args)
    results = []
    for size in (int(s) for s in args.sizes.split(",")):
        results.append(run_size(setup, size, args))
        with open(os.path.join(args.out, "results.json"), "w") as f:
            json.dump(results, f)
        with open(os.path.join(args.out, "table.md"), "w") as f:
            f.write(table(results) + "\n")
        plot(results, os.path.join(args.out, "convergence.png"))
    print("\n" + table(results))
    print(f"\nwrote {args.out}/results.json, table.md, convergence.png")
    return 0


# --------------------------------------------------------------------- the simulation objective
#: budgets (evaluation equivalents) of the simulation comparison, by problem size
SIM_BUDGET = {4: 400, 30: 2400}
SIM_METHODS = ("adam", "cma-es", "random", "adam-warm", "cma-es-warm", "random-warm")
SIM_LABELS = {
    "adam": "Adam",
    "cma-es": "CMA-ES",
    "random": "random search",
    "adam-warm": "Adam, linear warm start",
    "cma-es-warm": "CMA-ES, linear warm start",
    "random-warm": "random search, linear warm start",
}
#: budget fractions at which each method's best-so-far gains are validated
FRACTIONS = (0.05, 0.1, 0.15, 0.2, 0.3, 0.5, 0.75, 1.0)


class SimSetup:
    """The simulation comparison: the envelope schedule (``hj.tuning.default_schedule``) at 1
    design point (4 weights, anti-windup rate fixed at 1/s) or 6 (30 weights and the anti-windup
    rate, as ``tuning/tune_schedule.py`` tunes it; ``--fixed-anti-windup``: 30); training on
    the envelope runs (the climb's first ``--train-climb`` s) over ``--ensemble`` vehicles per
    seed; validation on the full runs, hard saturation, ``--held-out`` vehicles, as the same
    objective with each run normalised by the starting schedule's hard-saturation error there."""

    def __init__(self, args):
        self.args = args
        self.veh = hj.presets.parker2007()
        self.model = hj.uncertainty.scale_model(rel=0.05)
        self.train_runs = tu.envelope_runs(self.veh, climb_duration=args.train_climb)
        self.runs = tu.envelope_runs(self.veh)
        self.held = self.model.sample_vehicles(self.veh, jax.random.key(10_000), args.held_out)
        self.over_runs = tu.PowerMean(args.worst_run_power)
        self._ctrl, self._val = {}, {}

    def ctrl(self, size):
        if size not in self._ctrl:
            pts = {4: ((9.0, 1500.0),), 30: tu.DESIGN_POINTS}
            if size not in pts:
                raise SystemExit(f"--objective simulation: sizes 4 and 30, not {size}.")
            c = tu.default_schedule(self.veh, points=pts[size])
            aw = (-2.0, 2.0) if size == 30 and self.args.tune_anti_windup else None
            space = tu.scheduled_lqi_space(c, states=() if size == 4 else ("V",), anti_windup=aw)
            self._ctrl[size] = (c, space)
        return self._ctrl[size]

    def problem(self, size, seed):
        c, space = self.ctrl(size)
        train = self.model.sample_vehicles(
            self.veh, jax.random.fold_in(jax.random.key(seed), 1), self.args.ensemble
        )
        scales = tu.run_scales(c, self.train_runs, train)
        obj = tu.envelope_objective(self.train_runs, train, scales=scales, over_runs=self.over_runs)
        return tu.Problem(space, c, obj), train

    def validated(self, size):
        """The held-out problem (hard saturation, full runs); its objective is 1 per run at the
        starting schedule."""
        if size not in self._val:
            c, space = self.ctrl(size)
            scales = tu.run_scales(c, self.runs, self.held, saturation="hard")
            obj = tu.envelope_objective(
                self.runs,
                self.held,
                scales=scales,
                saturation="hard",
                max_steps=60_000,
                over_runs=self.over_runs,
            )
            self._val[size] = tu.Problem(space, c, obj)
        return self._val[size]


def _local_random(prob, centre_gains, budget, seed, loss, width=1.0):
    """Random search around ``centre_gains``: every free gain entry uniform within ``width`` (log10
    units) of the centre, clipped inside its bounds; the centre itself is the first sample."""
    rng = np.random.default_rng(1000 + seed)
    space = prob.space
    costs, best, gains = [], [], []
    b = np.inf
    t0 = time.perf_counter()
    for i in range(budget):
        g = {}
        for k in space.free:
            lo, hi = space.bounds[k]
            c = np.asarray(centre_gains[k], dtype=float)
            eps = 1e-6 * (hi - lo)
            if i == 0:
                g[k] = np.clip(c, lo + eps, hi - eps)
            else:
                g[k] = np.clip(c + rng.uniform(-width, width, c.shape), lo + eps, hi - eps)
        f = float(loss(space.params(g)))
        f = f if np.isfinite(f) else 1e6
        costs.append(f)
        b = min(b, f)
        best.append(b)
        gains.append(g)
    return costs, best, gains, time.perf_counter() - t0


def _cma_from(prob, x0_params, budget, seed, loss, sigma0):
    """CMA-ES from the unconstrained parameters ``x0_params`` (costs, best, gains, wall)."""
    import cma

    names = prob.space.free
    x0 = flat(x0_params, names)
    es = cma.CMAEvolutionStrategy(
        x0, sigma0, {"seed": seed + 1, "verbose": -9, "maxfevals": budget}
    )
    costs, best, gains = [], [], []
    b = np.inf
    t0 = time.perf_counter()
    while len(costs) < budget and not es.stop():
        xs = es.ask()
        fs = []
        for x in xs:
            if len(costs) >= budget:
                fs.append(np.inf)
                continue
            p = unflat(x, x0_params, names)
            f = float(loss(p))
            f = f if np.isfinite(f) else 1e6
            fs.append(f)
            costs.append(f)
            b = min(b, f)
            best.append(b)
            gains.append({k: np.asarray(v) for k, v in prob.space.gains(p).items()})
        es.tell(xs, fs)
    return costs, best, gains, time.perf_counter() - t0


def _best_gains_at(units, costs, gains, limit):
    c = np.where(np.asarray(units) <= limit + 1e-9, np.asarray(costs), np.inf)
    if not np.any(np.isfinite(c)):
        return None
    return gains[int(np.argmin(c))]


def run_simulation_size(setup, size, args, partial=None):
    c, space = setup.ctrl(size)
    prob0, _ = setup.problem(size, args.seed_offset)
    n_par = sum(int(np.size(v)) for v in space.params().values())
    gradient = tu.Reverse(checkpoints=tu.checkpoints_for(prob0, margin=2.0))
    t = time.perf_counter()
    t_eval, ratio = tu.gradient_cost_ratio(prob0, gradient=gradient, pairs=7)
    budget = int(round(args.budget_scale * SIM_BUDGET[size]))
    print(
        f"\n== simulation objective, {n_par} parameters ({c.n_points} design points): one "
        f"evaluation {1000 * t_eval:.0f} ms, one gradient {ratio:.2f} evaluations (measured in "
        f"{time.perf_counter() - t:.0f} s with compilation); budget {budget} evaluations",
        flush=True,
    )
    _size_header = dict(
        size=size,
        n_params=n_par,
        n_points=c.n_points,
        budget=budget,
        ratio=ratio,
        t_eval=t_eval,
        checkpoints=gradient.checkpoints,
    )
    val = setup.validated(size)
    val_arrays, val_static = eqx.partition(val, eqx.is_array)
    val_j = eqx.filter_jit(lambda p, a: eqx.combine(a, val_static).loss(p))
    validate = lambda g: float(val_j(space.params(g), val_arrays))
    g0 = {k: np.asarray(v) for k, v in space.initial.items()}
    v0 = validate(g0)
    _size_header["initial_validated"] = v0
    runs = []
    for seed in range(args.seed_offset, args.seed_offset + args.seeds):
        prob, train = setup.problem(size, seed)
        arrays, static = eqx.partition(prob, eqx.is_array)
        loss_j = eqx.filter_jit(lambda p, a: eqx.combine(a, static).loss(p))
        loss = lambda p: loss_j(p, arrays)
        row = dict(seed=seed, initial=float(loss(space.params())))
        # the linear warm start, charged its wall time in evaluations of this objective (the
        # second of two identical runs: compiled once, as the simulation objective is)
        lin_space = tu.scheduled_lqi_space(c, states=() if size == 4 else ("V",))
        lin_prob = tu.Problem(lin_space, c, tu.linear_warm_start_objective(c, train))
        for _ in range(2):
            t = time.perf_counter()
            lin = tu.optimize(
                lin_prob,
                optax.lbfgs(),
                steps=args.warm_steps,
                progress=False,
                patience=10**6,
                gradient=tu.Reverse(),
            )
            t_warm = time.perf_counter() - t
        warm_charge = t_warm / t_eval
        warm_gains = {**g0, **{k: np.asarray(v) for k, v in lin.gains.items() if k in g0}}
        row["warm"] = dict(
            wall=t_warm, charge=warm_charge, cost=float(loss(space.params(warm_gains)))
        )
        traces = {}
        row["methods"] = traces
        runs.append(row)
        opt = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(args.sim_lr))
        for name in [m for m in SIM_METHODS if m in args.methods]:
            warm = name.endswith("-warm")
            offset = warm_charge if warm else 0.0
            left = budget - offset
            if left <= 0:
                continue
            start = warm_gains if warm else g0
            if name.startswith("adam"):
                steps = max(2, math.floor(left / ratio))
                t = time.perf_counter()
                res = tu.optimize(
                    prob,
                    opt,
                    steps=steps,
                    params=space.params(start),
                    progress=False,
                    patience=10**6,
                    gradient=gradient,
                )
                wall = time.perf_counter() - t
                u = offset + ratio * np.arange(1, len(res.history.cost) + 1, dtype=float)
                costs, gl = np.asarray(res.history.cost), res.history.gains
                bestc = np.asarray(res.history.best_cost)
            elif name.startswith("cma"):
                costs, bestc, gl, wall = _cma_from(
                    prob, space.params(start), int(left), seed, loss, args.sigma0
                )
                u = offset + np.arange(1, len(costs) + 1, dtype=float)
            else:
                costs, bestc, gl, wall = _local_random(prob, start, int(left), seed, loss)
                u = offset + np.arange(1, len(costs) + 1, dtype=float)
            fr = {}
            for f in FRACTIONS:
                g = _best_gains_at(u, costs, gl, f * budget)
                fr[str(f)] = dict(
                    train=best_at(u, np.asarray(bestc), f * budget),
                    validated=validate(g) if g is not None else float("nan"),
                )
            b = np.asarray(bestc)
            late = best_at(u, b, 0.8 * budget)
            traces[name] = dict(
                units=u.tolist(),
                best=b.tolist(),
                wall=wall,
                fractions=fr,
                last_fifth_gain=float((late - b[-1]) / b[-1]) if np.isfinite(late) else None,
                gains={
                    k: np.asarray(v).tolist()
                    for k, v in _best_gains_at(u, costs, gl, budget).items()
                },
            )
            print(
                f"  seed {seed} {SIM_LABELS[name]:32s} best {fr['1.0']['train']:.4f}, validated "
                f"@20 % {fr['0.2']['validated']:.4f} @100 % {fr['1.0']['validated']:.4f} "
                f"({wall:.0f} s)",
                flush=True,
            )
            if partial is not None:  # what has run so far survives an interruption
                partial(dict(_size_header, runs=runs))
    return dict(
        size=size,
        n_params=n_par,
        n_points=c.n_points,
        budget=budget,
        ratio=ratio,
        t_eval=t_eval,
        checkpoints=gradient.checkpoints,
        initial_validated=v0,
        runs=runs,
    )


def simulation_table(results):
    lines = [
        "| parameters | method | best training @10 % / @100 % | validated @20 % | validated @100 % | "
        "best improved over the last fifth | budget to reach CMA-ES's validated @100 % | "
        "budget to reach random search's validated @100 % | wall (s) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]

    def med(values):
        # a warm-started method has no gains of its own before its warm start's charge is spent:
        # NaN there, counted as the worst (infinite) in the median
        vals = [math.inf if math.isnan(v) else v for v in values]
        return statistics.median(vals)

    def num(v):
        return f"{v:.4f}" if math.isfinite(v) else "(warm start)"

    for r in results:
        present = [m for m in SIM_METHODS if m in r["runs"][0]["methods"]]

        def final(m):
            if m not in present:
                return None
            return med(run["methods"][m]["fractions"]["1.0"]["validated"] for run in r["runs"])

        refs = (final("cma-es"), final("random"))
        for m in present:
            ms = [run["methods"][m] for run in r["runs"]]
            need = []
            for ref in refs:
                if ref is None:
                    need.append("—")
                    continue
                hits = []
                for t in ms:
                    ok = [float(f) for f in FRACTIONS if t["fractions"][str(f)]["validated"] <= ref]
                    hits.append(min(ok) if ok else math.inf)
                h = med(hits)
                need.append("never" if not math.isfinite(h) else f"{100 * h:.0f} %")
            gain = [t["last_fifth_gain"] for t in ms if t["last_fifth_gain"] is not None]
            lines.append(
                f"| {r['n_params']} | {SIM_LABELS[m]} | "
                f"{num(med(t['fractions']['0.1']['train'] for t in ms))} / "
                f"{num(med(t['fractions']['1.0']['train'] for t in ms))} | "
                f"{num(med(t['fractions']['0.2']['validated'] for t in ms))} | "
                f"{num(med(t['fractions']['1.0']['validated'] for t in ms))} | "
                f"{100 * med(gain):.1f} % | {need[0]} | {need[1]} | {med(t['wall'] for t in ms):.0f} |"
            )
        lines.append(
            f"| {r['n_params']} | start (Bryson weights, anti-windup 1/s) | "
            f"{med(run['initial'] for run in r['runs']):.4f} | | {r['initial_validated']:.4f} | | | | |"
        )
    return "\n".join(lines)


def simulation_plot(results, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colors = dict(zip(SIM_METHODS, ("C0", "C2", "C3", "C9", "C8", "C1")))
    fig, axes = plt.subplots(1, len(results), figsize=(6 * len(results), 4.2), squeeze=False)
    for ax, r in zip(axes[0], results):
        for m in SIM_METHODS:
            if m not in r["runs"][0]["methods"]:
                continue
            rr = [(run["methods"][m]["units"], run["methods"][m]["best"]) for run in r["runs"]]
            hj.plotting.budget_curve(ax, rr, r["budget"], color=colors[m], label=SIM_LABELS[m])
        ax.axvline(0.2 * r["budget"], color="0.7", lw=0.8)
        ax.set_title(f"nonlinear envelope runs, {r['n_params']} parameters")
        ax.set_xlabel("budget used (objective-evaluation equivalents)")
        ax.set_ylabel("best training cost so far")
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def simulation_merge(args):
    """Merge the seeds of several simulation results files, by problem size."""
    by_size: dict = {}
    for path in args.merge:
        with open(path) as f:
            for r in json.load(f):
                if r["size"] not in by_size:
                    by_size[r["size"]] = dict(r, runs=[])
                runs = {run["seed"]: run for run in by_size[r["size"]]["runs"]}
                for run in r["runs"]:
                    if run["seed"] in runs:  # the same seed's other methods, run in another process
                        clash = set(runs[run["seed"]]["methods"]) & set(run["methods"])
                        if clash:
                            raise SystemExit(
                                f"--merge: seed {run['seed']} at {r['size']} parameters has "
                                f"{sorted(clash)} in more than one file; merge each method once."
                            )
                        runs[run["seed"]]["methods"].update(run["methods"])
                    else:
                        by_size[r["size"]]["runs"].append(run)
    results = [by_size[k] for k in sorted(by_size)]
    for r in results:
        r["runs"].sort(key=lambda run: run["seed"])
        methods = [set(run["methods"]) for run in r["runs"]]
        if any(m != methods[0] for m in methods):
            raise SystemExit(
                f"--merge: at {r['size']} parameters the seeds have different methods "
                f"({[sorted(m) for m in methods]}); run the missing ones before merging."
            )
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "results.json"), "w") as f:
        json.dump(results, f)
    with open(os.path.join(args.out, "table.md"), "w") as f:
        f.write(simulation_table(results) + "\n")
    simulation_plot(results, os.path.join(args.out, "convergence.png"))
    print(simulation_table(results))
    return 0


def simulation_main(args):
    if args.no_cma:
        raise SystemExit(
            "--objective simulation compares with CMA-ES: install cma (pip install cma)."
        )
    # before the first computation (XLA reads its flags once): as tuning/tune_schedule.py runs
    hj.prefer_sequential_scheduler()
    hj.prefer_single_thread()
    hj.prefer_native_loops()
    hj.enable_x64()
    hj.enable_compilation_cache()
    os.makedirs(args.out, exist_ok=True)
    setup = SimSetup(args)
    sizes = (
        [int(s) for s in args.sizes.split(",")]
        if args.sizes != ",".join(map(str, SIZES))
        else [4, 30]
    )
    results = []

    def save(r):
        with open(os.path.join(args.out, "results.json"), "w") as f:
            json.dump(results + [r], f)

    for size in sizes:
        results.append(run_simulation_size(setup, size, args, partial=save))
        with open(os.path.join(args.out, "results.json"), "w") as f:
            json.dump(results, f)
        with open(os.path.join(args.out, "table.md"), "w") as f:
            f.write(simulation_table(results) + "\n")
        simulation_plot(results, os.path.join(args.out, "convergence.png"))
    print("\n" + simulation_table(results))
    print(f"\nwrote {args.out}/results.json, table.md, convergence.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
