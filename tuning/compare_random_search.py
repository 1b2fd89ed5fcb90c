"""Fair comparison of gradient-based tuning against the robustness thesis-style random search.

    python3 tuning/compare_random_search.py                       # all cases, 3 seeds
    python3 tuning/compare_random_search.py --cases fpa-new --seeds 5 --budget-scale 2

Same controller, objective and training ensemble for both methods (per seed a fresh training
ensemble; both methods see the same one). The budget is counted in *evaluation equivalents*: one
random sample is one objective evaluation; one gradient step costs the gradient's cost ratio to
one (jitted) objective evaluation, measured before the runs by alternating timings
(:func:`hsvjax.tuning.gradient_cost_ratio`, steady under load). The final gains of every run are
validated on a held-out ensemble (for the Lyapunov criterion: a finer condition grid). Writes
``results.json``, ``table.md`` and ``convergence.png`` to ``--out`` (default ``out/compare``).

Cases:
  lyapunov-original  the thesis' original law, K1..K4 on its Lyapunov criterion (smooth penalties),
                     Table 4.2 ranges (how the thesis chose its gains); gradient = 5 % random starts
                     then Adam (the criterion is multimodal).
  fpa-new, fpa-original  the thesis' laws on the γ step's simulation cost, ensemble mean over ±5 % vehicles,
                     wider gain ranges than Table 4.2; gradient = Adam from the thesis' gains.
  climb-feedback-linearization  Parker et al.'s (2007) feedback linearization on the climb (first
                     ``--climb-duration`` s) through its LQR weights (log-scaled, differentiable
                     Riccati), ±5 % ensemble.

The earlier case names ``s2-new``, ``s2-original``, ``s1-c1`` and the option ``--s1-duration`` are
still accepted (deprecated), also in a ``--merge`` file.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time

import jax
import numpy as np

import hsvjax as hj
from hsvjax import tuning as tu
from hsvjax.controllers import FeedbackLinearization, Hierarchical

CASES = ("lyapunov-original", "fpa-new", "fpa-original", "climb-feedback-linearization")
# the earlier names of the cases (deprecated, kept for one release)
OLD_CASES = {
    "s2-new": "fpa-new",
    "s2-original": "fpa-original",
    "s1-c1": "climb-feedback-linearization",
}
# what the plot and the table call each case
TITLES = {
    "lyapunov-original": "original hierarchical law, the thesis' Lyapunov criterion",
    "fpa-new": "new hierarchical law, 1° γ step",
    "fpa-original": "original hierarchical law, 1° γ step",
    "climb-feedback-linearization": "Parker et al. (2007) feedback linearization, climb",
}


def _case_name(case: str) -> str:
    """``case`` under its current name (an earlier name is mapped, with a note on stderr)."""
    if case in OLD_CASES:
        print(f"case {case!r} is now called {OLD_CASES[case]!r}", file=sys.stderr)
        return OLD_CASES[case]
    return case


def setup(case, args, seed):
    """(problem, validation problem, gradient options, random-search batch) for one case and seed."""
    key = jax.random.key(seed)
    held_key = jax.random.key(10_000)
    if case == "lyapunov-original":
        veh = hj.presets.three_mode()
        ctrl = Hierarchical.original(veh)
        space = tu.hierarchical_space(ctrl)
        prob = tu.Problem(space, ctrl, tu.lyapunov_objective(veh, _grid(veh, 3)))
        val = tu.Problem(space, ctrl, tu.lyapunov_objective(veh, _grid(veh, 4)))
        return prob, val, dict(starts_frac=0.05, lr=0.1), 100
    if case in ("fpa-new", "fpa-original"):
        veh = hj.presets.three_mode()
        sc = hj.scenarios.get("fpa_step")
        ctrl = Hierarchical.new(veh) if case == "fpa-new" else Hierarchical.original(veh)
        space = tu.hierarchical_space(ctrl, bounds=tu.HIERARCHICAL_WIDE)
        n = args.ensemble
    elif case == "climb-feedback-linearization":
        veh = hj.presets.parker2007()
        sc = hj.scenarios.get("parker_climb").with_duration(
            args.climb_duration, n_save=int(args.climb_duration) + 1
        )
        ctrl = FeedbackLinearization.parker2007(veh)
        space = tu.feedback_linearization_space(veh)
        n = max(2, args.ensemble - 1)
    else:
        raise SystemExit(f"unknown case {case!r}; choose from {CASES}.")
    model = hj.uncertainty.scale_model(rel=0.05)
    sampler = lambda k, m: model.sample_vehicles(veh, k, m)
    cost = tu.SimulationCost(sc)
    prob = tu.Problem(space, ctrl, tu.Ensemble(cost, sampler(jax.random.fold_in(key, 1), n)))
    val = tu.Problem(space, ctrl, tu.Ensemble(cost, sampler(held_key, args.held_out)))
    return prob, val, dict(starts_frac=0.0, lr=0.15), 4


_GRIDS = {}


def _grid(veh, n):
    if n not in _GRIDS:
        _GRIDS[n] = tu.condition_grid(veh, n=n)
    return _GRIDS[n]


def best_at(units, best, frac_budget):
    """Best cost reached within a budget (evaluation equivalents)."""
    ok = units <= frac_budget + 1e-9
    return float(np.min(best[ok])) if np.any(ok) else float("nan")


def run_case(case, args):
    prob0, _, opts, batch = setup(case, args, 0)
    # a gradient step is charged the gradient's cost in evaluations, measured by alternating timings
    # before the runs (tu.gradient_cost_ratio): steady under load, unlike in-run wall times
    t_fwd, ratio = tu.gradient_cost_ratio(prob0)
    t_grad = ratio * t_fwd
    budget = int(round(args.budget_scale * dict(zip(CASES, (600, 600, 600, 300)))[case]))
    starts = int(round(opts["starts_frac"] * budget))
    steps = max(1, math.ceil((budget - starts) / ratio))
    print(
        f"\n== {case}: one evaluation {t_fwd:.3g} s, one gradient step {t_grad:.3g} s "
        f"(= {ratio:.2f} evaluations); budget {budget} evaluations -> random search {budget} samples, "
        f"gradient {starts} random starts + {steps} Adam steps",
        flush=True,
    )
    runs = []
    for seed in range(args.seeds):
        prob, val, opts, batch = setup(case, args, seed)
        key = jax.random.key(100 + seed)
        t = time.perf_counter()
        rs = tu.random_search(prob, budget, key, batch=batch, progress=not args.no_progress)
        t_rs = time.perf_counter() - t
        t = time.perf_counter()
        gd = tu.optimize(
            prob,
            tu.default_optimizer(opts["lr"]),
            steps=steps,
            starts=starts,
            key=key,
            progress=not args.no_progress,
            patience=10**6,
        )
        t_gd = time.perf_counter() - t
        u_rs = np.arange(1, budget + 1, dtype=float)
        w_gd = np.asarray(gd.history.wall[starts:])
        # for information only (load-sensitive): the in-run step walls against the evaluation
        ratio_run = float(np.median(w_gd[1:]) / t_fwd) if len(w_gd) > 1 else float("nan")
        # random samples count one evaluation each; gradient steps `ratio` each
        n_gd = len(gd.history.cost) - starts
        u_gd = np.concatenate(
            [np.arange(1, starts + 1, dtype=float), starts + ratio * np.arange(1, n_gd + 1)]
        )
        row = dict(seed=seed, ratio_in_run=ratio_run)
        for name, res, u, wall in (("random", rs, u_rs, t_rs), ("gradient", gd, u_gd, t_gd)):
            b = np.asarray(res.history.best_cost)
            c = np.where(u <= budget + 1e-9, np.asarray(res.history.cost), np.inf)
            gains = res.history.gains[int(np.argmin(c))]  # best within the budget
            row[name] = dict(
                units=u.tolist(),
                best=b.tolist(),
                wall=wall,
                gains={k: np.asarray(v).tolist() for k, v in gains.items()},
                best_10=best_at(u, b, 0.1 * budget),
                best_50=best_at(u, b, 0.5 * budget),
                best_100=best_at(u, b, budget),
                validated=tu.evaluate(val, gains),
            )
        print(
            f"  seed {seed}: gradient step cost during the run {ratio_run:.2f} evaluations;"
            f" random search {np.median(rs.history.wall) / t_fwd:.2f} evaluations per sample (batched)"
        )
        print(
            f"  seed {seed}: random best {row['random']['best_100']:.5g} (validated {row['random']['validated']:.5g}, "
            f"{t_rs:.0f} s) | gradient best {row['gradient']['best_100']:.5g} at 10 % {row['gradient']['best_10']:.5g} "
            f"(validated {row['gradient']['validated']:.5g}, {t_gd:.0f} s)",
            flush=True,
        )
        runs.append(row)
    # starting point (the initial gains) for reference
    g0 = {k: np.asarray(v) for k, v in prob0.space.initial.items()}
    return dict(
        case=case,
        budget=budget,
        ratio=ratio,
        t_fwd=t_fwd,
        t_grad=t_grad,
        starts=starts,
        steps=steps,
        initial=tu.evaluate(prob0, g0),
        runs=runs,
    )


def med(xs):
    return statistics.median(xs)


def table(results):
    lines = [
        "| case | method | best @10 % | best @50 % | best @100 % | validated (held-out) | wall (s) | gradient @10 % ≤ random @100 %? | validated lower? |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        for m in ("random", "gradient"):
            v = lambda k: med([run[m][k] for run in r["runs"]])
            rng = lambda k: (
                min(run[m][k] for run in r["runs"]),
                max(run[m][k] for run in r["runs"]),
            )
            check1 = check2 = ""
            if m == "gradient":
                check1 = (
                    "yes"
                    if v("best_10") <= med([run["random"]["best_100"] for run in r["runs"]])
                    else "no"
                )
                check2 = (
                    "yes"
                    if v("validated") < med([run["random"]["validated"] for run in r["runs"]])
                    else "no"
                )
            lo, hi = rng("validated")
            lines.append(
                f"| {TITLES.get(r['case'], r['case'])} | {m} | {v('best_10'):.4g} | {v('best_50'):.4g} | {v('best_100'):.4g} | "
                f"{v('validated'):.4g} ({lo:.4g}–{hi:.4g}) | {v('wall'):.0f} | {check1} | {check2} |"
            )
    return "\n".join(lines)


def plot(results, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(results), figsize=(5 * len(results), 4), squeeze=False)
    for ax, r in zip(axes[0], results):
        for m, c in (("random", "C3"), ("gradient", "C0")):
            runs = [(run[m]["units"], run[m]["best"]) for run in r["runs"]]
            hj.plotting.budget_curve(ax, runs, r["budget"], color=c, label=m)
        ax.axhline(r["initial"], color="0.4", ls=":", label="initial gains")
        ax.set_title(TITLES.get(r["case"], r["case"]), fontsize=10)
        ax.set_xlabel("budget used (objective-evaluation equivalents)")
        ax.set_ylabel("best cost so far")
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cases", default=",".join(CASES))
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--budget-scale", type=float, default=1.0)
    p.add_argument(
        "--ensemble",
        type=int,
        default=3,
        help="training vehicles (the γ step cases; the climb uses one fewer)",
    )
    p.add_argument("--held-out", type=int, default=8, help="held-out validation vehicles")
    p.add_argument(
        "--climb-duration",
        type=float,
        default=100.0,
        help="seconds of the climb simulated in the climb case (default 100)",
    )
    p.add_argument(  # the earlier spelling (deprecated)
        "--s1-duration",
        dest="climb_duration",
        type=float,
        default=argparse.SUPPRESS,
        help=argparse.SUPPRESS,
    )
    p.add_argument("--out", default="out/compare")
    p.add_argument(
        "--merge",
        default=None,
        help="results.json of an earlier run to include in the table and plot",
    )
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    hj.prefer_sequential_scheduler()  # before the first computation
    hj.enable_x64()
    hj.enable_compilation_cache(
        os.environ.get(
            "JAX_COMPILATION_CACHE_DIR", os.path.join(os.path.dirname(__file__), "..", ".jax_cache")
        )
    )
    os.makedirs(args.out, exist_ok=True)
    results = []
    if args.merge:
        with open(args.merge) as f:
            results = json.load(f)
        for r in results:
            r["case"] = OLD_CASES.get(r["case"], r["case"])
    for case in args.cases.split(","):
        results.append(run_case(_case_name(case.strip()), args))
        with open(os.path.join(args.out, "results.json"), "w") as f:
            json.dump(results, f)
        with open(os.path.join(args.out, "table.md"), "w") as f:
            f.write(table(results) + "\n")
        plot(results, os.path.join(args.out, "convergence.png"))
    print("\n" + table(results))
    print(f"\nwrote {args.out}/results.json, table.md, convergence.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
