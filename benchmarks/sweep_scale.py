"""Sweep at scale: an N-sample uncertainty sweep of the thesis' γ step (``hj.sweep``) on this
machine's CPUs, against a per-sample scipy ``solve_ivp`` loop of the same closed loop measured on a
subset, in the same process.

    python benchmarks/sweep_scale.py                       # n = 100,000 (the target case)
    python benchmarks/sweep_scale.py --n 2000 --n-scipy 6  # a short run
    python benchmarks/sweep_scale.py --n 20000 --dask-workers 2

What runs: plant ``three_mode`` perturbed by ``hj.uncertainty.table_5_1(--level)``, scenario
``fpa_step`` (7 s, 141 saved points), controller ``--controller`` (``new``: the thesis' gains; ``original``:
K2 = 0.03), hard saturation, Tsit5 rtol = atol = 1e-7 on the scaled state (the library defaults).
The sweep writes its chunks to ``--path`` (deleted first).

* Compile: a warm-up sweep of one chunk into a temporary folder (timed: trace + compile + one
  chunk + the nominal run), so the timed sweep reuses the compiled chunk program. The timed sweep
  includes its own nominal run (one extra chunk) and all file writes.
* scipy: for the first ``--n-scipy`` samples, the trim (``hj.trim``, jitted) and
  ``scipy.integrate.solve_ivp`` (RK45, rtol 1e-7, per-component atol 1e-7 × the library's state
  scales, max step 0.05 s as the scenario) of the closed loop, with the same departure rule as the library
  (terminal event: α outside the vehicle's fit envelope). **The right-hand side is the library's
  closed-loop vector field (plant + hierarchical controller) jitted with JAX and called from Python**
  — there is no independent numpy transcription of the hierarchical controllers — so the baseline
  pays JAX's per-call dispatch (tens of µs) instead of numpy's; the ratio is per sample.
* Peak memory: ``resource.getrusage`` ``ru_maxrss`` of this process (RUSAGE_SELF) and of its
  finished children (RUSAGE_CHILDREN, e.g. Dask workers), printed after each phase.

Targets printed beside the numbers: peak memory ≤ 4 GB whatever N, ≥ 100× the scipy loop's
throughput, and the 100,000-sample sweep in ≤ 30 minutes (for smaller N, extrapolated linearly).
"""

from __future__ import annotations

import argparse
import os
import pathlib
import shutil
import sys
import tempfile
import time
import warnings

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import scipy.integrate  # noqa: E402
from _common import load, mark, maxrss_gb, sequential_scheduler  # noqa: E402
from jax.flatten_util import ravel_pytree  # noqa: E402

import hsvjax as hj  # noqa: E402
from hsvjax._dynamics import state_scale  # noqa: E402
from hsvjax._simulate import closed_loop_rhs, initial_state  # noqa: E402

sequential_scheduler()  # before the first computation

TARGET_MEM_GB, TARGET_RATIO, TARGET_100K_S = 4.0, 100.0, 1800.0


def scipy_loop(veh, ctrl, sc, model, rows, gamma_sweep):
    """Per-sample trim + solve_ivp of the closed loop; returns (seconds per sample list, details)."""
    trim = jax.jit(lambda v: hj.trim(sc.apply_limits(v), sc.condition, throw=False))
    v0 = sc.apply_limits(veh)
    tp0 = trim(veh)
    y0_tree = (initial_state(v0, sc, tp0), ctrl.init(tp0, sc.reference(0.0)))
    _, unravel = ravel_pytree(y0_tree)
    scale = np.asarray(ravel_pytree((state_scale(y0_tree[0]), ctrl.state_scale(y0_tree[1])))[0])

    @jax.jit
    def f(t, y, v):
        return ravel_pytree(closed_loop_rhs(v, ctrl, sc, "hard")(t, unravel(y)))[0]

    @jax.jit
    def y0_of(v):
        tp = hj.trim(v, sc.condition, throw=False)
        return ravel_pytree((initial_state(v, sc, tp), ctrl.init(tp, sc.reference(0.0))))[0]

    # compile both (not timed)
    vv = sc.apply_limits(model.vehicle(veh, jnp.asarray(rows[0])))
    f(0.0, y0_of(vv), vv).block_until_ready()
    ts = np.linspace(0.0, sc.duration, sc.n_save)
    i_alpha = 2  # state order: h, V, alpha, theta, Q, ...
    per, out = [], []
    for j, row in enumerate(rows):
        t0 = time.perf_counter()
        v = sc.apply_limits(model.vehicle(veh, jnp.asarray(row)))
        y0 = np.asarray(y0_of(v))
        lo, hi = float(v.alpha_min), float(v.alpha_max)
        ev = lambda t, y: min(y[i_alpha] - lo, hi - y[i_alpha])
        ev.terminal = True
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sol = scipy.integrate.solve_ivp(
                lambda t, y: np.asarray(f(t, y, v)),
                (0.0, sc.duration),
                y0,
                method="RK45",
                rtol=1e-7,
                atol=1e-7 * scale,
                max_step=sc.max_step,
                first_step=0.01,
                t_eval=ts,
                events=ev,
            )
        per.append(time.perf_counter() - t0)
        g = np.degrees(sol.y[3, -1] - sol.y[2, -1]) if sol.status == 0 else np.nan
        out.append((sol.status, sol.nfev, sol.t[-1], g, gamma_sweep[j]))
        print(
            f"  sample {j}: {per[-1]:6.2f} s, {sol.nfev} RHS calls, status {sol.status} "
            f"(t_end {sol.t[-1]:.2f} s); final gamma scipy {g:.6f} vs sweep {gamma_sweep[j]:.6f} deg",
            flush=True,
        )
    return per, out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=100_000)
    p.add_argument("--chunk-size", type=int, default=512)
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--n-scipy", type=int, default=6)
    p.add_argument("--controller", default="new", choices=("new", "original"))
    p.add_argument("--level", default="2%", choices=("2%", "20%"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--path", default="runs/bench_sweep_scale")
    p.add_argument("--dask-workers", type=int, default=0)
    p.add_argument(
        "--threads", type=int, default=None, help="hj.sweep's threads (default: one per core)"
    )
    p.add_argument(
        "--baseline-n",
        type=int,
        default=0,
        help="first sweep this many samples with threads=1 (chunks one after another) and print "
        "the timed sweep's speed-up over it (0: skip)",
    )
    args = p.parse_args(argv)

    veh = hj.presets.three_mode()
    sc = hj.scenarios.get("fpa_step")
    G = hj.controllers.HierarchicalGains
    ctrl = (
        hj.controllers.Hierarchical.new(veh, gains=G.thesis())
        if args.controller == "new"
        else hj.controllers.Hierarchical.original(veh, gains=G(K2=0.03))
    )
    model = hj.uncertainty.table_5_1(args.level)
    key = jax.random.key(args.seed)
    print(
        f"hsvjax sweep benchmark: fpa_step, {args.controller} controller, Table 5.1 {args.level}, n = {args.n}, "
        f"chunk {args.chunk_size}, batch {args.batch_size}; jax {jax.__version__}, {os.cpu_count()} CPUs; {load()}"
    )
    client = None
    if args.dask_workers:
        from distributed import Client, LocalCluster

        client = Client(
            LocalCluster(n_workers=args.dask_workers, threads_per_worker=1, processes=True)
        )
        print(f"  Dask LocalCluster with {args.dask_workers} worker processes")

    kw = dict(chunk_size=args.chunk_size, batch_size=args.batch_size, progress=False)
    warm = pathlib.Path(tempfile.mkdtemp())
    t0, c0 = time.perf_counter(), time.process_time()
    hj.sweep(veh, ctrl, sc, model, n=args.chunk_size, key=key, path=warm / "w", **kw)
    t_warm, c_warm = time.perf_counter() - t0, time.process_time() - c0
    shutil.rmtree(warm, ignore_errors=True)
    print(
        f"warm-up (trace + compile + nominal + one chunk of {args.chunk_size}): {t_warm:.1f} s wall, "
        f"{c_warm:.1f} s CPU; peak RSS self/children {maxrss_gb()[0]:.2f} / {maxrss_gb()[1]:.2f} GB"
    )

    sps_one = None
    if args.baseline_n:
        base = pathlib.Path(tempfile.mkdtemp())
        t0, c0 = time.perf_counter(), time.process_time()
        hj.sweep(veh, ctrl, sc, model, n=args.baseline_n, key=key, path=base / "b", threads=1, **kw)
        wall1, cpu1 = time.perf_counter() - t0, time.process_time() - c0
        shutil.rmtree(base, ignore_errors=True)
        sps_one = args.baseline_n / wall1
        print(
            f"baseline, threads=1 (one chunk at a time), n = {args.baseline_n}: {wall1:.1f} s wall, "
            f"{cpu1:.1f} s CPU (cores busy {cpu1 / wall1:.2f}) -> {sps_one:.1f} samples/s"
        )

    path = pathlib.Path(args.path)
    shutil.rmtree(path, ignore_errors=True)
    t0, c0 = time.perf_counter(), time.process_time()
    out = hj.sweep(
        veh,
        ctrl,
        sc,
        model,
        n=args.n,
        key=key,
        path=path,
        client=client,
        threads=args.threads,
        **dict(kw, progress=True),
    )
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    sps = args.n / wall
    if sps_one is not None:
        print(
            f"threads={args.threads or 'default'}: {sps:.1f} samples/s, {sps / sps_one:.2f}x the "
            f"one-chunk-at-a-time baseline (cores busy {cpu / wall:.2f})"
        )
    mem_self, mem_kids = maxrss_gb()
    print(
        f"sweep of {args.n}: {wall:.1f} s wall, {cpu:.1f} s CPU (this process) -> {sps:.1f} samples/s; "
        f"{out.n_failed} failed ({out.failures()}); mean solver steps {np.mean(out.num_steps):.0f} "
        f"(successful {np.mean(out.num_steps[out.ok]):.0f}); {load()}"
    )
    print(
        f"  peak RSS self {mem_self:.2f} GB, children {mem_kids:.2f} GB "
        f"(target <= {TARGET_MEM_GB:g} GB: {mark(max(mem_self, mem_kids) <= TARGET_MEM_GB)})"
    )
    t100k = 100_000 / sps
    print(
        f"  100,000 samples at this rate: {t100k / 60:.1f} min "
        f"(target <= {TARGET_100K_S / 60:.0f} min: {mark(t100k <= TARGET_100K_S)})"
        + ("" if args.n == 100_000 else f" [extrapolated linearly from n = {args.n}]")
    )

    print(
        f"\nscipy solve_ivp loop on the first {args.n_scipy} samples (JAX-jitted RHS called from Python)"
    )
    rows = out.params[: args.n_scipy]
    per, det = scipy_loop(veh, ctrl, sc, model, rows, out["gamma_final"][: args.n_scipy])
    sps_scipy = len(per) / sum(per)
    # the same samples in the sweep: their share of the sweep's cost is unknown, so compare per sample
    # of the same mix (successful and departed) as the sweep: the subset's failed share is printed
    n_fail_sub = int(np.sum(~out.ok[: args.n_scipy]))
    print(
        f"  scipy: {sps_scipy:.3f} samples/s ({np.mean(per):.2f} s per sample; {n_fail_sub} of {args.n_scipy} "
        f"depart in the sweep, {out.n_failed / out.n_done:.0%} of the whole sweep)"
    )
    ok_both = [d for d in det if d[0] == 0 and np.isfinite(d[4])]
    if ok_both:
        print(
            f"  final gamma, scipy vs sweep, max |diff| = {max(abs(d[3] - d[4]) for d in ok_both):.2e} deg "
            f"over {len(ok_both)} successful samples"
        )
    ratio = sps / sps_scipy
    succ = [p_ for p_, d in zip(per, det) if d[0] == 0]
    # The subset's mix of successful/departed samples differs from the sweep's, and departed runs are
    # cheap: estimate the scipy loop on the sweep's mix from its cost per RHS call times the RHS calls
    # the sweep's runs needed (6 per solver step of Tsit5 / RK45).
    per_call = sum(per) / sum(d[1] for d in det)
    est = per_call * 6.0 * float(np.mean(out.num_steps))
    ratio_mix = sps * est
    ratio_cpu = (args.n / cpu) * est
    print(f"\nsummary ({load()})")
    print(
        f"  sweep: {sps:.1f} samples/s, n = {args.n}, {wall:.0f} s; compile/warm-up {t_warm:.0f} s"
    )
    print(
        f"  scipy loop: {sps_scipy:.3f} samples/s on {args.n_scipy}; ratio {ratio:.0f}x on that subset "
        f"(target >= {TARGET_RATIO:g}x: {mark(ratio >= TARGET_RATIO)})"
    )
    print(
        f"  scipy estimated on the sweep's mix ({1e6 * per_call:.0f} us per RHS call x 6 x "
        f"{np.mean(out.num_steps):.0f} mean steps = {est:.2f} s per sample): ratio {ratio_mix:.0f}x by wall time "
        f"(target: {mark(ratio_mix >= TARGET_RATIO)}), {ratio_cpu:.0f}x with the sweep's process CPU time"
    )
    print(
        f"  sweep by process CPU time: {args.n / cpu:.1f} samples/s "
        f"(100,000 in {100_000 / (args.n / cpu) / 60:.1f} min of CPU)"
    )
    if succ:
        print(f"  scipy on its successful samples only: {np.mean(succ):.2f} s per sample")
    print(
        f"  peak RSS self / children: {mem_self:.2f} / {mem_kids:.2f} GB; 100k-sample time "
        f"{t100k / 60:.1f} min ({'measured' if args.n == 100_000 else 'extrapolated'})"
    )
    if client is not None:
        client.close()


if __name__ == "__main__":
    sys.exit(main())
