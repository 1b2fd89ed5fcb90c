"""Trim + linearize + poles + zeros of an uncertainty ensemble: one vmapped JAX call against a
python-control loop.

The ensemble is the parker2007 vehicle with every lift, drag and moment coefficient (``CL_*``,
``CD_*``, ``CM_*``) and each of the eight thrust coefficients (``beta``) scaled by an independent
U(0.95, 1.05) factor, drawn from an explicit PRNG key (``--seed``). Each member is trimmed in level
flight at 85,000 ft and 7702.08 ft/s, linearized for (Phi, delta_e) -> (V, gamma), and factored
into poles and transmission zeros.

* JAX: ``jax.jit(jax.vmap(trim -> linearize -> poles_zeros))`` over all ``--n`` vehicles. Tracing,
  compilation and the run are timed separately (ahead-of-time ``lower``/``compile``), and the run
  blocks on the *output* (``jax.block_until_ready``); the run time is the best of ``--repeat``.
* python-control: for the first ``--n-loop`` vehicles of the same ensemble, in a Python loop, a
  ``control.NonlinearIOSystem`` wrapping the independent numpy transcription of the model
  (``tests/reference_model.py``), ``control.find_operating_point``, ``control.linearize``,
  ``.poles()`` and ``.zeros()`` (slycot's AB08ND when installed). The loop runs on a subset, so
  the comparison is per vehicle: (loop time / n_loop) / (JAX run time / n).

The zeros of both are compared member by member: each finite JAX zero is matched to the nearest
python-control zero, and the difference is reported relative to ``max(|z|, 1 rad/s)`` (so the
zero at the origin is compared absolutely). Two comparisons are printed: the whole pipelines
(python-control's finite-difference Jacobians against JAX's exact ones), and the JAX Jacobians
factored by python-control (the zero algorithm alone).

Run from the repository root::

    python benchmarks/linearize_batch.py                 # 1000 vehicles, loop over 50
    python benchmarks/linearize_batch.py --n 200 --n-loop 20 --seed 1
"""

from __future__ import annotations

import argparse
import pathlib
import platform
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import _common  # noqa: E402
import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _common import mark  # noqa: E402

import hsvjax as hj  # noqa: E402

_common.sequential_scheduler()  # before the first computation
_common.single_thread_from_argv()

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))
from reference_model import NumpyVehicle  # noqa: E402  (independent numpy transcription)

H, V = 85_000.0, 7702.0808
COND = hj.FlightCondition(h=H, V=V, gamma=0.0)
INPUTS, OUTPUTS = ("Phi", "delta_e"), ("V", "gamma")
GROUPS = tuple(
    f.name for f in hj.FIELDS if f.name.startswith(("CL_", "CD_", "CM_")) or f.name == "beta"
)

# Targets printed beside the measurements.
TARGET_SPEEDUP = 150.0
TARGET_COMPILE_S = 20.0
TARGET_ZERO_REL = 1e-6


def perturb(veh: hj.Vehicle, key, *, rel=0.05) -> hj.Vehicle:
    """Scale every coefficient of GROUPS by an independent U(1 - rel, 1 + rel) factor."""
    keys = jax.random.split(key, len(GROUPS))
    new = [
        getattr(veh, n)
        * (1.0 + rel * jax.random.uniform(k, jnp.shape(getattr(veh, n)), minval=-1.0, maxval=1.0))
        for n, k in zip(GROUPS, keys)
    ]
    return eqx.tree_at(lambda v: [getattr(v, n) for n in GROUPS], veh, new)


def analyse_one(veh: hj.Vehicle):
    """Trim, linearize, poles and zeros of one vehicle (vmapped below)."""
    tp = hj.trim(veh, COND, throw=False)
    lin = hj.linearize(veh, tp, inputs=INPUTS, outputs=OUTPUTS)
    pz = hj.poles_zeros(lin)
    return tp.converged, lin, pz


def _stage_trim(veh):
    return hj.trim(veh, COND, throw=False)


def _stage_linearize(veh):
    return hj.linearize(veh, _stage_trim(veh), inputs=INPUTS, outputs=OUTPUTS)


def _stage_poles(veh):
    from hsvjax import _linalg  # the eigenvalue routine poles_zeros uses for the poles

    lin = _stage_linearize(veh)
    return lin, _linalg.eigvals(lin.A)


# Growing prefixes of analyse_one, for --stages.
STAGES = (
    ("trim", _stage_trim),
    ("+ linearize", _stage_linearize),
    ("+ poles", _stage_poles),
    ("+ zeros (all)", analyse_one),
)


def time_stages(batch, repeat: int):
    """Best-of-``repeat`` wall / CPU time of ``jit(vmap(prefix))`` for growing prefixes."""
    rows = []
    for name, f in STAGES:
        compiled = jax.jit(jax.vmap(f)).lower(batch).compile()
        jax.block_until_ready(compiled(batch))
        runs = []
        for _ in range(repeat):
            with Timer() as t:
                jax.block_until_ready(compiled(batch))
            runs.append(t)
        rows.append((name, min(runs, key=lambda r: r.wall)))
    return rows


def control_one(nv: NumpyVehicle, control, fd_eps: float):
    """The same work with python-control on the numpy model: returns (x_eq, u_eq, poles, zeros)."""
    n = nv.n_airframe
    sys_nl = control.NonlinearIOSystem(
        lambda t, x, u, params: nv.f(x, u, actuators=False),
        lambda t, x, u, params: nv.outputs(x, u, OUTPUTS),
        states=n,
        inputs=2,
        outputs=2,
        name="hsv",
    )
    # Same initial guess as hj.trim: alpha = 0.03, Phi = 0.3, delta_e = 0.2, eta = 0.
    x0 = np.zeros(n)
    x0[:4] = (H, V, 0.03, 0.03)
    u0 = np.array([0.3, 0.2])
    # h and V fixed (ix), gamma = 0 (iy, y0), and every state derivative but h_dot zero (idx):
    # n - 1 + 1 equations in n - 2 states + 2 inputs, solved by scipy.optimize.root ("hybr").
    op = control.find_operating_point(
        sys_nl,
        x0,
        u0,
        y0=[V, 0.0],
        ix=[0, 1],
        iy=[1],
        idx=list(range(1, n)),
        root_kwargs=dict(tol=1e-13),
        return_result=True,
    )
    if not op.result.success:
        raise RuntimeError(f"find_operating_point failed: {op.result.message}")
    lin = control.linearize(sys_nl, op.states, op.inputs, eps=fd_eps)
    return op.states, op.inputs, lin.poles(), lin.zeros()


def match_rel(z_ref, z_other):
    """Max over z in z_ref of |z - nearest(z_other)| / max(|z|, 1); inf if the counts differ."""
    z_ref, z_other = np.asarray(z_ref), np.asarray(z_other)
    z_other = z_other[np.isfinite(z_other)]
    if z_ref.size != z_other.size:
        return np.inf
    if z_ref.size == 0:
        return 0.0
    d = np.abs(z_ref[:, None] - z_other[None, :]).min(axis=1)
    return float(np.max(d / np.maximum(np.abs(z_ref), 1.0)))


class Timer:
    """Wall-clock and process CPU time of a ``with`` block (CPU time is the steadier number on a
    shared machine; XLA may use several threads, so it can exceed the wall time)."""

    def __enter__(self):
        self._w, self._c = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc):
        self.wall = time.perf_counter() - self._w
        self.cpu = time.process_time() - self._c

    def __str__(self):
        return f"{self.wall:.4g} / {self.cpu:.4g} s"


def main(argv=None):
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--n", type=int, default=1000, help="ensemble size of the JAX call (default 1000)"
    )
    parser.add_argument(
        "--n-loop",
        type=int,
        default=50,
        help="vehicles done by the python-control loop, the first of the ensemble (default 50)",
    )
    parser.add_argument("--seed", type=int, default=0, help="PRNG seed of the ensemble (default 0)")
    parser.add_argument(
        "--repeat", type=int, default=5, help="timed runs of the compiled JAX call (default 5)"
    )
    parser.add_argument(
        "--pairs",
        type=int,
        default=5,
        help="blocks the loop is split into, each timed right after the JAX call (default 5)",
    )
    parser.add_argument(
        "--fd-eps",
        type=float,
        default=1e-6,
        help="step of control.linearize's forward differences (its default 1e-6)",
    )
    parser.add_argument(
        "--stages",
        action="store_true",
        help="also time growing prefixes of the JAX pipeline (trim; + linearize; + poles; all)",
    )
    parser.add_argument(
        "--single-thread",
        action="store_true",
        help=_common.SINGLE_THREAD_HELP,
    )
    args = parser.parse_args(argv)
    _common.report_pool(args.single_thread)
    if not 0 < args.n_loop <= args.n:
        parser.error("--n-loop must be between 1 and --n")

    import control

    try:
        import slycot  # noqa: F401

        zeros_method = "slycot AB08ND"
    except ImportError:
        zeros_method = "scipy QZ (slycot not installed)"

    print(
        f"hsvjax {hj.__version__}, jax {jax.__version__} on {jax.devices()[0].platform} "
        f"({jax.devices()[0].device_kind}), python-control {control.__version__}, zeros by {zeros_method}; "
        f"{platform.processor() or platform.machine()}"
    )
    print(
        f"ensemble: parker2007, +-5 % uniform on {', '.join(GROUPS)}; n = {args.n}, seed = {args.seed}"
    )

    base = hj.presets.parker2007()
    batch = jax.vmap(lambda k: perturb(base, k))(
        jax.random.split(jax.random.key(args.seed), args.n)
    )
    batch = jax.block_until_ready(batch)

    # ---- JAX: one vmapped, jitted call --------------------------------------------------------
    fn = jax.jit(jax.vmap(analyse_one))
    with Timer() as t_trace:
        lowered = fn.lower(batch)
    with Timer() as t_compile:
        compiled = lowered.compile()
    out = jax.block_until_ready(compiled(batch))  # first run (warm-up)
    runs = []
    for _ in range(args.repeat):
        with Timer() as t:
            out = jax.block_until_ready(compiled(batch))
        runs.append(t)
    converged, lin, pz = out
    t_run = min(runs, key=lambda r: r.wall)
    t_build = t_trace.wall + t_compile.wall
    per_jax = t_run.wall / args.n
    conv = np.asarray(converged)
    print(
        f"\nJAX  trim+linearize+poles+zeros, {args.n} vehicles in one vmapped jit call   (wall s / CPU s)"
    )
    print(
        f"  trace+lower {t_trace}, compile {t_compile}; together {t_build:.2f} s wall "
        f"(target <= {TARGET_COMPILE_S:g} s: {mark(t_build <= TARGET_COMPILE_S)})"
    )
    print(
        f"  run (compiled, best of {args.repeat}) {t_run} = {1e3 * per_jax:.4f} ms per vehicle "
        f"(median {np.median([r.wall for r in runs]):.4f} s wall); converged {conv.sum()} of {args.n}"
    )

    if args.stages:
        print(
            f"  stages (growing prefixes, each its own jit(vmap) call, best of {args.repeat}; "
            "wall / CPU s per call, CPU us per vehicle):"
        )
        for name, t in time_stages(batch, args.repeat):
            print(f"    {name:14s} {t} = {1e6 * t.cpu / args.n:.2f} us CPU per vehicle")

    # ---- python-control loop on a subset ------------------------------------------------------
    members = [
        NumpyVehicle.from_hsvjax(jax.tree.map(lambda a: a[i], batch)) for i in range(args.n_loop)
    ]
    # The loop runs in blocks, each right after a best-of-``repeat`` JAX run: a pair's ratio is
    # then measured under the same machine conditions (other tenants' load drifts).
    blocks = np.array_split(np.arange(args.n_loop), min(args.pairs, args.n_loop))
    results, pair_ratios, loop_wall, loop_cpu = [], [], 0.0, 0.0
    for block in blocks:
        jax_runs = []
        for _ in range(args.repeat):
            with Timer() as t:
                jax.block_until_ready(compiled(batch))
            jax_runs.append(t)
        t_jax = min(jax_runs, key=lambda r: r.wall)
        with Timer() as t_block:
            for i in block:
                results.append(control_one(members[i], control, args.fd_eps))
        loop_wall += t_block.wall
        loop_cpu += t_block.cpu
        pair_ratios.append((t_block.wall / len(block)) / (t_jax.wall / args.n))
    per_loop = loop_wall / args.n_loop
    print(
        f"\npython-control loop (build NonlinearIOSystem, find_operating_point, linearize, poles, "
        f"zeros) over the first {args.n_loop} vehicles only, in {len(blocks)} blocks   (wall s / CPU s)"
    )
    print(f"  {loop_wall:.4g} / {loop_cpu:.4g} s = {1e3 * per_loop:.4f} ms per vehicle")
    ratio = per_loop / per_jax
    ratio_cpu = (loop_cpu / args.n_loop) / (t_run.cpu / args.n)
    ratio_pairs = float(np.median(pair_ratios))
    print(
        f"\nspeed-up per vehicle, loop / JAX after compilation: median of {len(blocks)} pairs "
        f"(a loop block / the best of {args.repeat} JAX runs just before it) {ratio_pairs:.1f}x wall "
        f"(target >= {TARGET_SPEEDUP:g}x: {mark(ratio_pairs >= TARGET_SPEEDUP)}; the pairs "
        f"{', '.join(f'{r:.0f}' for r in pair_ratios)}); whole loop / best JAX run {ratio:.1f}x wall, "
        f"{ratio_cpu:.1f}x in CPU time"
    )

    # ---- agreement -------------------------------------------------------------------------
    zj = np.asarray(pz.zeros)
    isz = np.asarray(pz.is_zero)
    pj = np.asarray(pz.poles)
    A, B, C, D = (np.asarray(m) for m in (lin.A, lin.B, lin.C, lin.D))
    x0j = np.asarray(lin.x0)
    u0j = np.asarray(lin.u0)
    rel_pipe, rel_alg, rel_poles, rel_trim = [], [], [], []
    for i, (x_eq, u_eq, p_c, z_c) in enumerate(results):
        if not conv[i]:
            continue
        z_jax = zj[i][isz[i]]
        rel_pipe.append(match_rel(z_jax, z_c))
        rel_alg.append(match_rel(z_jax, control.ss(A[i], B[i], C[i], D[i]).zeros()))
        rel_poles.append(match_rel(pj[i], p_c))
        scale = np.maximum(np.abs(np.concatenate([x0j[i], u0j[i]])), 1e-2)
        rel_trim.append(
            float(
                np.max(
                    np.abs(np.concatenate([x_eq, u_eq]) - np.concatenate([x0j[i], u0j[i]])) / scale
                )
            )
        )
    n_cmp = len(rel_pipe)
    print(
        f"\nagreement over the {n_cmp} converged loop vehicles (difference / max(|value|, 1), nearest match)"
    )
    print(f"  trim (x, u), relative to max(|value|, 0.01): {max(rel_trim):.2e}")
    print(f"  poles, whole pipeline:                      {max(rel_poles):.2e}")
    print(
        f"  zeros, whole pipeline (control's FD Jacobians, eps = {args.fd_eps:g}): {max(rel_pipe):.2e} "
        f"(target <= {TARGET_ZERO_REL:g}: {mark(max(rel_pipe) <= TARGET_ZERO_REL)})"
    )
    print(
        f"  zeros, JAX Jacobians factored by python-control:  {max(rel_alg):.2e} "
        f"(target <= {TARGET_ZERO_REL:g}: {mark(max(rel_alg) <= TARGET_ZERO_REL)})"
    )
    print(f"  finite zeros per JAX member: {sorted(set(np.sum(isz[conv], axis=1).tolist()))}")


if __name__ == "__main__":
    main()
