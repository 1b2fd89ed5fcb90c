"""Cost of a gradient against the forward evaluation, for the tuning problems of ``tuning/optimize_gains.py``.

    python benchmarks/gradient_cost.py                  # default problem: new hierarchical law, γ step, 3 vehicles
    python benchmarks/gradient_cost.py --ensemble 1 --repeat 2
    python benchmarks/gradient_cost.py --feedback-linearization --modes forward,reverse-sized --optimize-steps 0

For each gradient mode (:class:`hsvjax.tuning.Forward`, :class:`~hsvjax.tuning.Reverse` with
diffrax's default checkpoints and with checkpoints sized to the step count) it prints the compile
time (first call minus a warm call) and the warm time of ``value_and_grad`` as a ratio to the warm
forward evaluation of the same objective, all in one process. Targets: value_and_grad ≤
2.5× the forward evaluation on the 4-gain problem; the gradient compiles in ≤ 20 s
(``--feedback-linearization``: Parker et al.'s feedback-linearizing controller on the climb,
≤ 60 s). Compile times are measured without a persistent compilation cache.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import equinox as eqx
import jax
import jax.numpy as jnp

sys.path.insert(0, os.path.dirname(__file__))
import _common  # noqa: E402

import hsvjax as hj  # noqa: E402
from hsvjax import tuning as tu  # noqa: E402
from hsvjax.controllers import Hierarchical, ScheduledHierarchical  # noqa: E402


def _problem(veh, scenario, ctrl, space, n_ensemble, rel, seed):
    """(problem, veh, scenario, ctrl): the mean simulation cost over ``n_ensemble`` vehicles
    perturbed by ``rel`` (the nominal vehicle alone for ``n_ensemble <= 1``)."""
    cost = tu.SimulationCost(scenario)
    if n_ensemble <= 1:
        obj = tu.Nominal(cost, veh)
    else:
        model = hj.uncertainty.scale_model(rel=rel)
        obj = tu.Ensemble(
            cost,
            model.sample_vehicles(veh, jax.random.fold_in(jax.random.key(seed), 1), n_ensemble),
        )
    return tu.Problem(space, ctrl, obj), veh, scenario, ctrl


def fpa_step_problem(n_ensemble: int, rel: float = 0.05, seed: int = 0):
    """The default problem of tuning/optimize_gains.py: the new hierarchical law's K1..K4 on the
    γ step, mean simulation cost over ``n_ensemble`` perturbed three-mode vehicles (smooth saturation)."""
    veh = hj.presets.get("three_mode")
    scenario = hj.scenarios.get("fpa_step")
    ctrl = Hierarchical.new(veh)
    space = tu.hierarchical_space(ctrl, bounds=tu.HIERARCHICAL_WIDE)
    return _problem(veh, scenario, ctrl, space, n_ensemble, rel, seed)


def scheduled_problem(n_ensemble: int, machs, qbars, rel: float = 0.05, seed: int = 0):
    """The same γ-step problem with K1..K4 scheduled over (Mach, qbar) design points
    (:class:`hsvjax.controllers.ScheduledHierarchical`, 4 parameters per point): the many-parameter
    case (target: reverse mode ≤ 4x the evaluation for ≥ 30 parameters)."""
    _, veh, scenario, base = fpa_step_problem(1)
    conds = [hj.FlightCondition(mach=m, qbar=q) for m in machs for q in qbars]
    ctrl = ScheduledHierarchical.from_points(base, veh, conds)
    space = tu.scheduled_hierarchical_space(ctrl)
    cost = tu.SimulationCost(scenario)
    model = hj.uncertainty.scale_model(rel=rel)
    obj = tu.Ensemble(
        cost, model.sample_vehicles(veh, jax.random.fold_in(jax.random.key(seed), 1), n_ensemble)
    )
    return tu.Problem(space, ctrl, obj), veh, scenario, ctrl


def climb_problem(n_ensemble: int, duration: float = 100.0, rel: float = 0.05, seed: int = 0):
    """The climb case of tuning/compare_random_search.py: Parker et al.'s feedback-linearizing
    controller tuned through its 10 LQR weights (:func:`hsvjax.tuning.feedback_linearization_space`)
    on the first ``duration`` s of the Parker climb, mean simulation cost over ``n_ensemble``
    perturbed parker2007 vehicles. Its Lie derivatives (Taylor-mode AD) make it the slowest
    program to trace and compile (target: its gradient compiles in ≤ 60 s)."""
    from hsvjax.controllers import FeedbackLinearization

    veh = hj.presets.parker2007()
    scenario = hj.scenarios.get("parker_climb").with_duration(duration, n_save=int(duration) + 1)
    ctrl = FeedbackLinearization.parker2007(veh)
    space = tu.feedback_linearization_space(veh)
    return _problem(veh, scenario, ctrl, space, n_ensemble, rel, seed)


# XLA CPU backend options (each on when its key is present) tried with the native loops:
# sibling kernels reading the same operands fuse into one multi-output kernel, and computations
# called from several places are copied after fusion instead of before
FUSION_OPTIONS = "xla_cpu_use_multi_output_fusion,xla_cpu_flatten_after_fusion"


@eqx.filter_jit
def _loss(params, arrays, static):
    return eqx.combine(arrays, static).loss(params, None)


def timed(f, repeat):
    """(compile s, best warm wall s, process CPU s of that run)."""
    t0 = time.perf_counter()
    jax.block_until_ready(f())
    first = time.perf_counter() - t0
    runs = []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        jax.block_until_ready(f())
        runs.append((time.perf_counter() - t0, time.process_time() - c0))
    warm, cpu = min(runs)
    return max(first - warm, 0.0), warm, cpu


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--ensemble", type=int, default=3)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument(
        "--modes",
        default=None,
        help="comma-separated, of forward, reverse (diffrax's default checkpoints), reverse-sized "
        "(default: all three; reverse is left out under native loops, where its recomputation "
        "is not safe: see hj.prefer_native_loops)",
    )
    p.add_argument("--pairs", type=int, default=9, help="alternating timing pairs per mode")
    p.add_argument(
        "--optimize-steps", type=int, default=8, help="also time tu.optimize's steps (0: skip)"
    )
    p.add_argument(
        "--scheduled",
        action="store_true",
        help="K1..K4 scheduled over 8 (Mach, qbar) points (32 parameters) instead of 4 gains",
    )
    p.add_argument(
        "--feedback-linearization",
        action="store_true",
        help="Parker et al.'s feedback linearization through its 10 LQR weights on the climb",
    )
    p.add_argument(
        "--prefer-compile-speed",
        action="store_true",
        help="call hj.prefer_compile_speed() first (XLA's classic CPU kernel emitters)",
    )
    p.add_argument(
        "--xla-threads",
        action="store_true",
        help="keep XLA's CPU thread pool (default: hj.prefer_single_thread(), as the main job "
        "tuning/optimize_gains.py does)",
    )
    p.add_argument(
        "--xla-fusion-options",
        action="store_true",
        help="also turn on XLA's multi-output fusion and flatten-after-fusion in the native loops' "
        "option map (an experiment, not used by hsvjax: XLA aborted compiling another program "
        "with multi-output fusion; see benchmarks/README.md)",
    )
    p.add_argument(
        "--no-native-loops",
        action="store_true",
        help="leave the solver loops to XLA's runtime (default: hj.prefer_native_loops(), as the "
        "main job does)",
    )
    args = p.parse_args(argv)
    if args.xla_fusion_options and args.no_native_loops:
        p.error("--xla-fusion-options goes with the native loops: leave out --no-native-loops")
    _common.sequential_scheduler()
    if not args.xla_threads:
        hj.prefer_single_thread()
    if args.xla_fusion_options:
        # XLA keeps one map of backend options: the native loops' threshold and the two fusion
        # options together (as prefer_native_loops adds its flag: never over the user's own map)
        hj._config._add_flag(f"{hj._config.SMALL_LOOP_FLAG},{FUSION_OPTIONS}")
    if not args.no_native_loops:
        hj.prefer_native_loops()
    if args.modes is None:
        native = hj._config.native_loops_active()
        args.modes = "forward,reverse-sized" if native else "forward,reverse,reverse-sized"
    if args.prefer_compile_speed and not hj.prefer_compile_speed():
        print("prefer_compile_speed() did not apply (see its warning)", flush=True)
    hj.enable_x64()
    if args.feedback_linearization:
        problem, veh, scenario, ctrl = climb_problem(args.ensemble)
    elif args.scheduled:
        problem, veh, scenario, ctrl = scheduled_problem(
            args.ensemble, (9.5, 10.0, 10.5, 11.0), (1200.0, 1800.0)
        )
    else:
        problem, veh, scenario, ctrl = fpa_step_problem(args.ensemble)
    params = problem.space.params()
    n_par = sum(int(v.size) for v in params.values())
    target = 4.0 if n_par >= 30 else 2.5
    compile_target = 60.0 if args.feedback_linearization else 20.0
    print(
        f"problem: {scenario.name} ({scenario.duration:g} s), {args.ensemble} vehicle(s), free gains "
        f"{', '.join(problem.space.free)} ({n_par} parameters); {_common.load()}; XLA_FLAGS="
        f"{os.environ.get('XLA_FLAGS', '')!r}, PJRT_NPROC={os.environ.get('PJRT_NPROC', 'unset')}",
        flush=True,
    )
    steps = int(
        hj.simulate(
            veh, ctrl, scenario, saturation="smooth", rtol=1e-6, atol=1e-6, max_steps=20_000
        ).num_steps
    )
    print(f"solver steps of the nominal run: {steps}", flush=True)
    arrays, static = eqx.partition(problem, eqx.is_array)
    c_fwd, t_fwd, cpu_fwd = timed(lambda: _loss(params, arrays, static), args.repeat)
    print(
        f"forward evaluation: compile {c_fwd:.1f} s, run {t_fwd * 1e3:.2f} ms wall / {cpu_fwd * 1e3:.2f} ms CPU",
        flush=True,
    )
    modes = dict(
        forward=tu.Forward(),
        reverse=tu.Reverse(),
        **{"reverse-sized": tu.Reverse(checkpoints=int(1.25 * steps) + 16)},
    )
    for name in args.modes.split(","):
        mode = modes[name]
        c, t, cpu = timed(lambda: tu.value_and_grad(problem, params, gradient=mode), args.repeat)
        val, g = tu.value_and_grad(problem, params, gradient=mode)
        ratio = t / t_fwd
        # the same ratio by alternating timings (robust to other jobs' load): the figure to quote
        _, alt = tu.gradient_cost_ratio(problem, params, gradient=mode, pairs=args.pairs)
        print(
            f"{name:14s} gradient / evaluation, median of {args.pairs} alternating pairs: {alt:.2f}x "
            f"[≤ {target:g}x: {_common.mark(alt <= target)}]",
            flush=True,
        )
        print(
            f"{name:14s} value_and_grad: compile {c:.1f} s, run {t * 1e3:.2f} ms = {ratio:.2f}x forward "
            f"(CPU {cpu * 1e3:.2f} ms = {cpu / max(cpu_fwd, 1e-9):.2f}x) "
            f"[≤ {target:g}x: {_common.mark(ratio <= target)}; compile ≤ {compile_target:g} s: "
            f"{_common.mark(c <= compile_target)}]  "
            f"value {float(val):.6g}, grad norm {float(jnp.sqrt(sum(jnp.sum(v**2) for v in g.values()))):.6g}",
            flush=True,
        )
    if args.optimize_steps:
        # the in-loop cost of tu.optimize's steps (Auto mode: forward here), the way
        # tuning/compare_random_search.py accounts for them; the gains move, and so do the step counts
        r = tu.optimize(
            problem,
            tu.default_optimizer(0.15),
            steps=args.optimize_steps,
            progress=False,
            patience=10**6,
        )
        walls = sorted(r.history.wall[1:])
        med = walls[len(walls) // 2]
        print(
            f"tu.optimize ({type(r.gradient).__name__}): median step {med:.3f} s = {med / t_fwd:.2f}x the "
            f"forward evaluation at the initial gains (first step incl. compile {r.history.wall[0]:.1f} s)",
            flush=True,
        )
    print(f"peak memory {_common.maxrss_mib():.0f} MiB; {_common.load()}")


if __name__ == "__main__":
    main()
