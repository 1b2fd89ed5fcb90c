"""XLA's CPU kernel emitters: compile and run times with ``hj.prefer_compile_speed()`` (the classic
LLVM IR emitters, ``--xla_cpu_use_fusion_emitters=false``) against XLA's default (the MLIR fusion
emitters), case by case.

    python benchmarks/compile_flags.py                     # all cases, 2 alternating repeats
    python benchmarks/compile_flags.py --cases loop_margin fpa_step_simulate --repeat 3
    python benchmarks/compile_flags.py --quick             # the two cheap cases, 1 repeat

``XLA_FLAGS`` is read once per process, so each measurement runs in a fresh child process (this
script with ``--child CASE``); the two settings alternate, their order swapped every repeat, and
the medians are compared. Without a persistent compilation cache: every compile is cold. Cases:

* ``loop_margin``: the loop transfer of the hierarchical controller on the three-mode vehicle
  (trim, Jacobians, controller state solve) and the elevator loop's disk margin on 400
  frequencies (a notebook's design-study program; no ODE solve).
* ``fpa_step_simulate``: one γ-step simulation, hierarchical controller (compile, then the median of 15
  runs).
* ``fl_reverse``: the reverse-mode gradient of a 4 s tracking cost of Parker et al.'s
  feedback-linearizing controller w.r.t. its outer-loop gains (the test suite's largest program).
* ``climb_ensemble``: ``simulate_ensemble`` of 128 perturbed vehicles in one vmapped batch, 100 s of
  the climb, same controller (compile, then the median of 3 runs): vmapped work, where the default
  emitters are better.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

CASES = ("loop_margin", "fpa_step_simulate", "fl_reverse", "climb_ensemble")
QUICK = ("loop_margin", "fpa_step_simulate")
OLD_CASES = {"s2_simulate": "fpa_step_simulate"}  # earlier names (deprecated)


def _child(case: str) -> dict:
    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import numpy as np

    import hsvjax as hj

    hj.enable_x64()
    out: dict = {}

    def timed(f, *args, runs=0):
        t0 = time.perf_counter()
        lowered = jax.jit(f).lower(*args)
        t1 = time.perf_counter()
        compiled = lowered.compile()
        t2 = time.perf_counter()
        out.update(lower=t1 - t0, compile=t2 - t1)
        jax.block_until_ready(compiled(*args))
        ts = []
        for _ in range(runs):
            a = time.perf_counter()
            jax.block_until_ready(compiled(*args))
            ts.append(time.perf_counter() - a)
        if ts:
            out["run"] = statistics.median(ts)

    if case in ("loop_margin", "fpa_step_simulate"):
        three = hj.presets.three_mode()
        step = hj.scenarios.get("fpa_step", three)
        hier = hj.controllers.Hierarchical.new(three)
        if case == "loop_margin":
            w = jnp.asarray(np.logspace(-2, 2.5, 400))
            timed(
                lambda c: hj.loop_disk_margins(hj.loop_transfer(three, c, step), w).disk_margin[1],
                hier,
            )
        else:
            timed(lambda c: hj.simulate(three, c, step).x.V[-1], hier, runs=15)
    else:
        parker = hj.presets.parker2007()
        ctrl = hj.controllers.FeedbackLinearization.parker2007(parker)
        climb = hj.scenarios.get("parker_climb", parker)
        if case == "fl_reverse":
            scen = climb.with_duration(4.0, 17)

            def cost(k_v, k_g):
                c = eqx.tree_at(lambda c: (c.K_V, c.K_gamma), ctrl, (k_v, k_g))
                res = hj.simulate(
                    parker, c, scen, saturation="smooth", rtol=1e-10, atol=1e-10, max_steps=4000
                )
                e_v = (res.x.V - res.ref.V) / 100.0
                e_g = (res.gamma - res.ref.gamma) / 0.01
                return jnp.mean(e_v**2 + e_g**2)

            timed(jax.grad(cost, argnums=(0, 1)), ctrl.K_V, ctrl.K_gamma)
        else:
            scen = climb.with_duration(100.0, 101)
            vehs = hj.uncertainty.scale_model(rel=0.05).sample_vehicles(
                parker, jax.random.key(0), 128
            )
            timed(
                lambda v: hj.simulate_ensemble(v, ctrl, scen, batch_size=128).x.V[:, -1],
                vehs,
                runs=3,
            )
    return out


def _run(case: str, fast: bool) -> dict:
    env = dict(os.environ)
    flags = env.get("XLA_FLAGS", "").replace("--xla_cpu_use_fusion_emitters=false", "")
    env["XLA_FLAGS"] = flags.strip()
    env["HSVJAX_BENCH_FAST_COMPILE"] = "1" if fast else "0"
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    p = subprocess.run(
        [sys.executable, __file__, "--child", case],
        env=env,
        capture_output=True,
        text=True,
        check=False,
    )
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("{")]
    if p.returncode != 0 or not lines:
        raise RuntimeError(f"child {case} (fast={fast}) failed:\n{p.stderr[-3000:]}")
    return json.loads(lines[-1])


def main(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--cases",
        nargs="+",
        choices=CASES,
        default=None,
        type=lambda c: OLD_CASES.get(c, c),  # an earlier name still works
    )
    p.add_argument("--repeat", type=int, default=None, help="alternating repeats (default 2)")
    p.add_argument(
        "--quick", action="store_true", help="loop_margin and fpa_step_simulate, 1 repeat"
    )
    p.add_argument("--child", choices=CASES, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    sys.path.insert(0, os.path.dirname(__file__))
    import _common

    if args.child:
        _common.sequential_scheduler()
        if os.environ.get("HSVJAX_BENCH_FAST_COMPILE") == "1":
            import hsvjax as hj

            if not hj.prefer_compile_speed():
                raise SystemExit("prefer_compile_speed() did not apply on this jaxlib")
        print(json.dumps(_child(args.child)), flush=True)
        return
    cases = args.cases or (QUICK if args.quick else CASES)
    repeat = args.repeat or (1 if args.quick else 2)
    print(f"XLA CPU kernel emitters, {repeat} alternating repeat(s); {_common.load()}", flush=True)
    results: dict = {c: {True: [], False: []} for c in cases}
    for r in range(repeat):
        for case in cases:
            for fast in (r % 2 == 1, r % 2 == 0):
                res = _run(case, fast)
                results[case][fast].append(res)
                label = "prefer_compile_speed" if fast else "XLA default"
                run = f", run {res['run']:.3f} s" if "run" in res else ""
                print(
                    f"  [{r + 1}] {case:15s} {label:21s} lower {res['lower']:6.1f} s, "
                    f"compile {res['compile']:6.1f} s{run}; {_common.load()}",
                    flush=True,
                )
    print("\nmedians (classic emitters / XLA default; below 1 = faster with prefer_compile_speed):")
    for case in cases:
        d, f = results[case][False], results[case][True]

        def med(rs, k):
            return statistics.median(x[k] for x in rs)

        line = (
            f"  {case:15s} compile {med(f, 'compile'):6.1f} / {med(d, 'compile'):6.1f} s = "
            f"{med(f, 'compile') / med(d, 'compile'):.2f}"
        )
        if "run" in d[0]:
            line += (
                f"; run {med(f, 'run'):.3f} / {med(d, 'run'):.3f} s = "
                f"{med(f, 'run') / med(d, 'run'):.2f}"
            )
        print(line)


if __name__ == "__main__":
    main()
