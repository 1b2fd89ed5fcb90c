"""Closed-loop ensemble throughput: Parker et al. 2007's climb under their feedback-linearizing
controller for an uncertainty ensemble, one compiled ``hj.simulate_ensemble`` call against the same
closed loop in numpy + scipy.

The ensemble is the parker2007 vehicle with six independent U(0.95, 1.05) factors drawn from an
explicit PRNG key (``--seed``): one on ``m``, one on ``Iyy``, and one per coefficient group — every
lift coefficient ``CL_*``, every drag coefficient ``CD_*``, every moment coefficient ``CM_*`` and the
eight thrust coefficients ``beta`` (each group scaled by its one factor). The controller is Parker
et al.'s approximate feedback linearization (``FeedbackLinearization.parker2007`` on the *nominal*
vehicle, with its default LQR weights); the scenario is ``parker_climb`` (400 s, hard saturation,
actuators on).

* JAX: ``jax.jit`` of ``hj.simulate_ensemble`` over all ``--n`` members, ``--batch-size`` at a time.
  Tracing + lowering + compilation (ahead of time, ``.lower().compile()``) is timed separately from
  the run, and the run blocks on the output (``jax.block_until_ready``). No persistent
  compilation cache is used, so the compile time is a cold one.
* numpy/scipy: the same closed loop written in numpy — the plant is the independent transcription
  ``tests/reference_model.py`` (with the commands clipped to the vehicle's limits, as the library's
  hard saturation does), the controller's inner loop uses Lie derivatives of the control-oriented
  model (docs/model.md) derived
  *symbolically* here with sympy and lambdified (``L_f V .. L_f^3 V``, ``L_f gamma .. L_f^3 gamma``
  and the decoupling matrix), the reference model and the climb profile are re-written in numpy.
  It is integrated member by member with ``scipy.integrate.solve_ivp`` (RK45 = Dormand-Prince 5(4),
  Parker et al.'s integrator) for the first ``--n-scipy`` members. hj.simulate integrates the state
  divided by per-state scales with rtol = atol = 1e-7 on the scaled state, which is the same as
  rtol = 1e-7 and a per-component atol = 1e-7 * scale on the unscaled state (both solvers use the
  RMS norm of err / (atol + rtol |y|)); the scales are taken from the library so the two agree.
  Same max step (0.1 s) and first step (0.01 s). The scipy loop has no departure event (the JAX runs
  carry one), which only favours scipy. The comparison is per simulation.

Before timing, the symbolic Lie derivatives are checked against the library's
(``hsvjax.controllers.feedback_linearization.lie_derivatives``, nested Taylor-mode AD) at one state
away from trim, to 1e-9 relative; and the scipy trajectories are compared with the JAX ones of the
same members.

Gradient: one reverse-mode gradient (``jax.value_and_grad``, diffrax's default
``RecursiveCheckpointAdjoint``) of the ensemble-mean cost

    J = mean over members of  integral_0^T [ ((V - V_m) / V_m)^2 + ((gamma - gamma_m) / 1 deg)^2 ] dt

(V_m, gamma_m: the controller's reference-model outputs, i.e. the filtered commands the loop tracks; trapezoid
rule on the saved 1 s grid) with respect to the gains ``(ctrl.K_V, ctrl.K_gamma)``, with
``saturation="smooth"``, on the first ``--n-grad`` members; its run time is divided by the run time
of the forward evaluation of the same J (same members, same saturation). Both compile times are
printed too.

Peak memory is ``resource.getrusage(RUSAGE_SELF).ru_maxrss``: the process-wide high-water mark
(JAX buffers, XLA compilation, sympy, scipy all count), printed after each phase.

Run from the repository root::

    python benchmarks/ensemble_throughput.py --quick          # n = 16, 40 s of the climb: a smoke run
    python benchmarks/ensemble_throughput.py                  # n = 1024, scipy on 8, gradient on 64
    python benchmarks/ensemble_throughput.py --n 256 --n-scipy 4 --n-grad 16 --batch-size 128
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import pathlib
import platform
import sys
import time
import warnings

import jax

jax.config.update("jax_enable_x64", True)

import _common  # noqa: E402
import diffrax  # noqa: E402
import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import scipy  # noqa: E402
import scipy.integrate  # noqa: E402
import sympy as sp  # noqa: E402  (its version is printed)

import hsvjax as hj  # noqa: E402

_common.sequential_scheduler()  # before the first computation
_common.single_thread_from_argv()
from hsvjax._dynamics import STATE_SCALES  # noqa: E402  (the scales hj.simulate divides by)

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))
import reference_model as rm  # noqa: E402  (independent numpy transcription of the plant)
from _common import load, mark, maxrss_mib  # noqa: E402
from com_sympy import check_lie, com_lie_functions  # noqa: E402  (the symbolic oracle)

# ---- the ensemble -----------------------------------------------------------------------------

GROUPS = {
    "m": ("m",),
    "Iyy": ("Iyy",),
    "lift": tuple(f.name for f in hj.FIELDS if f.name.startswith("CL_")),
    "drag": tuple(f.name for f in hj.FIELDS if f.name.startswith("CD_")),
    "moment": tuple(f.name for f in hj.FIELDS if f.name.startswith("CM_")),
    "thrust": ("beta",),
}
REL = 0.05

# Targets printed beside the measurements.
TARGET_SPEEDUP = 100.0
TARGET_GRAD_RATIO = 5.0
TARGET_COMPILE_S = 30.0

RTOL = ATOL = 1e-7  # hj.simulate's defaults (on the scaled state)
GAMMA_NORM = math.radians(1.0)  # gamma error normalisation of the cost (rad)


def perturb(veh: hj.Vehicle, key) -> hj.Vehicle:
    """One factor U(1 - REL, 1 + REL) per group of GROUPS, applied to every field of the group."""
    factors = 1.0 + REL * jax.random.uniform(key, (len(GROUPS),), minval=-1.0, maxval=1.0)
    names = [n for group in GROUPS.values() for n in group]
    scale = {n: factors[i] for i, group in enumerate(GROUPS.values()) for n in group}
    return eqx.tree_at(
        lambda v: [getattr(v, n) for n in names], veh, [getattr(veh, n) * scale[n] for n in names]
    )


def ensemble(veh: hj.Vehicle, seed: int, n: int) -> hj.Vehicle:
    keys = jax.random.split(jax.random.key(seed), n)
    return jax.block_until_ready(jax.vmap(lambda k: perturb(veh, k))(keys))


def member(batch: hj.Vehicle, i: int) -> hj.Vehicle:
    return jax.tree_util.tree_map(lambda a: a[i], batch)


def shortened(scenario, duration: float):
    """The scenario over ``duration`` seconds, saved every second (``Scenario.with_duration``;
    early checkouts raised ``TypeError`` there, as ``eqx.tree_at`` cannot replace static fields,
    so fall back to ``dataclasses.replace``)."""
    n_save = int(round(duration)) + 1
    try:
        return scenario.with_duration(duration, n_save)
    except TypeError:
        return dataclasses.replace(scenario, duration=float(duration), n_save=n_save)


# ---- the closed loop in numpy -------------------------------------------------------------------

# 1976 atmosphere temperature table on geopotential altitude (from the numpy transcription's layers).
_LAYER_H = np.array([base for base, _ in rm._STD_LAYERS] + [rm._STD_TOP])
_LAYER_T = np.concatenate(
    [
        [288.15],
        288.15 + np.cumsum(np.array([lapse for _, lapse in rm._STD_LAYERS]) * np.diff(_LAYER_H)),
    ]
)


def speed_of_sound(h_ft: float) -> float:
    z = h_ft * rm.FT
    hp = rm.R_EARTH * z / (rm.R_EARTH + z)
    return math.sqrt(rm.GAMMA_AIR * rm.R_AIR * float(np.interp(hp, _LAYER_H, _LAYER_T))) / rm.FT


class NumpyClimb:
    """The climb's commands (the numbers of the ``parker_climb`` scenario's ClimbProfile)."""

    def __init__(self, prof):
        get = lambda k: float(np.asarray(getattr(prof, k)))
        self.h0, self.qbar, self.mach = get("h0"), get("qbar"), get("mach_hold")
        self.r1, self.r2, self.r3 = (float(r) for r in np.asarray(prof.rates))
        self.tm, self.tl, self.w = get("t_mach"), get("t_level"), get("width")
        self.rho0, self.hr, self.hs = get("rho0"), get("h_rho0"), get("hs")

    def _s(self, t, tc):
        return 0.5 * (1.0 + math.tanh(2.0 * (t - tc) / self.w))

    def _int_s(self, t, tc):  # integral of _s from -inf: 0.5 s + (w/4) log(2 cosh(2 s / w))
        s = t - tc
        x = 2.0 * s / self.w
        return 0.5 * s + 0.25 * self.w * float(np.logaddexp(x, -x))

    def __call__(self, t):
        hdot = (
            self.r1
            + (self.r2 - self.r1) * self._s(t, self.tm)
            + (self.r3 - self.r2) * self._s(t, self.tl)
        )
        h = (
            self.h0
            + self.r1 * t
            + (self.r2 - self.r1) * (self._int_s(t, self.tm) - self._int_s(0.0, self.tm))
            + (self.r3 - self.r2) * (self._int_s(t, self.tl) - self._int_s(0.0, self.tl))
        )
        v_q = math.sqrt(2.0 * self.qbar / (self.rho0 * math.exp(-(h - self.hr) / self.hs)))
        wm = self._s(t, self.tm)
        V = (1.0 - wm) * v_q + wm * self.mach * speed_of_sound(h)
        return V, math.asin(hdot / V)


def numpy_closed_loop(nv: rm.NumpyVehicle, lie_fn, K_V, K_g, omega_ref, climb, limits):
    """``rhs(t, y)`` of plant (12 states, tests/reference_model.py order) + controller (8 states: reference
    models of V and gamma, 3 each, then the two error integrals)."""
    K_V = [float(k) for k in K_V]
    K_g = [float(k) for k in K_g]
    w = float(omega_ref)
    w3, w2_3, w_3 = w**3, 3.0 * w**2, 3.0 * w
    Phi_lo, Phi_hi, de_lo, de_hi = limits
    f_plant = nv.f

    def rhs(t, y):
        h, V, al, th, Q = y[0], y[1], y[2], y[3], y[4]
        P, Pd = y[9], y[10]
        rV0, rV1, rV2, rg0, rg1, rg2, iV, ig = y[12:20]
        Vr, gr = climb(t)
        dV2 = w3 * (Vr - rV0) - w2_3 * rV1 - w_3 * rV2
        dg2 = w3 * (gr - rg0) - w2_3 * rg1 - w_3 * rg2
        LV1, LV2, LV3, Lg1, Lg2, Lg3, a11, a12, a21, a22 = lie_fn(V, al, th, Q, P, Pd, h)
        gam = th - al
        uV = dV2 - (K_V[0] * (V - rV0) + K_V[1] * (LV1 - rV1) + K_V[2] * (LV2 - rV2) + K_V[3] * iV)
        ug = dg2 - (
            K_g[0] * (gam - rg0) + K_g[1] * (Lg1 - rg1) + K_g[2] * (Lg2 - rg2) + K_g[3] * ig
        )
        vV, vg = uV - LV3, ug - Lg3
        det = a11 * a22 - a12 * a21
        Phi_c = (a22 * vV - a12 * vg) / det
        de_c = (a11 * vg - a21 * vV) / det
        Phi_c = min(max(Phi_c, Phi_lo), Phi_hi)  # hard saturation of the commands (docs/model.md)
        de_c = min(max(de_c, de_lo), de_hi)
        xd = f_plant(y[:12], np.array([Phi_c, de_c]), actuators=True)
        return np.concatenate([xd, [rV1, rV2, dV2, rg1, rg2, dg2, V - rV0, gam - rg0]])

    return rhs


def numpy_initial_state(nv: rm.NumpyVehicle, h0: float, qbar: float):
    """Trim (numpy/scipy) at h0, qbar in level flight, actuators at rest, controller at rest."""
    V0 = math.sqrt(2.0 * qbar / rm.density(h0, nv.rho0, nv.h0, nv.hs))
    x0, u0 = nv.trim(h=h0, V=V0)
    x = nv.with_actuators(x0, u0)
    gam0 = x[3] - x[2]
    return np.concatenate([x, [V0, 0.0, 0.0, gam0, 0.0, 0.0, 0.0, 0.0]])


# ---- JAX programs -------------------------------------------------------------------------------


def tracking_cost(res: hj.Simulation):
    """Per-member integral of the squared normalised tracking error (trapezoid on the save grid);
    samples after a member's end are masked out."""
    eV = (res.x.V - res.xc.ref_V[..., 0]) / res.xc.ref_V[..., 0]
    eg = (res.gamma - res.xc.ref_gamma[..., 0]) / GAMMA_NORM
    e2 = jnp.where(res.valid, eV**2 + eg**2, 0.0)
    dt = jnp.diff(res.ts, axis=-1)
    return jnp.sum(0.5 * (e2[..., 1:] + e2[..., :-1]) * dt, axis=-1)


def aot(fn, *args):
    """Ahead-of-time trace+lower and compile: returns (compiled, t_lower, t_compile, cpu_total)
    (wall seconds, and the process CPU seconds of both together)."""
    c0, t0 = time.process_time(), time.perf_counter()
    lowered = fn.lower(*args)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    return compiled, t1 - t0, t2 - t1, time.process_time() - c0


def timed(compiled, *args):
    """Run a compiled program, blocking on its output: (out, wall s, process CPU s)."""
    c0, t0 = time.process_time(), time.perf_counter()
    out = jax.block_until_ready(compiled(*args))
    return out, time.perf_counter() - t0, time.process_time() - c0


def timed_best(compiled, *args, repeat=1):
    """``timed`` ``repeat`` times: (out, best wall s, CPU s of that run, all wall times)."""
    runs = [timed(compiled, *args) for _ in range(repeat)]
    best = min(runs, key=lambda r: r[1])
    return best[0], best[1], best[2], [r[1] for r in runs]


def main(argv=None):
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--n",
        type=int,
        default=None,
        help="ensemble size of the JAX run (default 1024; --quick 16)",
    )
    parser.add_argument(
        "--n-scipy",
        type=int,
        default=None,
        help="members integrated by the scipy loop, the first of the ensemble (default 8; --quick 2)",
    )
    parser.add_argument(
        "--n-grad",
        type=int,
        default=None,
        help="members of the gradient ensemble, the first of the ensemble (default 64; --quick 4)",
    )
    parser.add_argument(
        "--batch-size",
        type=int,
        default=256,
        help="simulate_ensemble's batch_size (default 256: vmapped chunks of 256 members)",
    )
    parser.add_argument("--seed", type=int, default=0, help="PRNG seed of the ensemble (default 0)")
    parser.add_argument(
        "--duration",
        type=float,
        default=None,
        help="scenario duration, s (default 400; --quick 40)",
    )
    parser.add_argument("--quick", action="store_true", help="smoke run: n = 16, 40 s of the climb")
    parser.add_argument("--no-grad", action="store_true", help="skip the gradient part")
    parser.add_argument(
        "--repeat-grad",
        type=int,
        default=2,
        help="timed runs of the forward J and of the gradient; the best is used (default 2)",
    )
    parser.add_argument(
        "--checkpoints",
        type=int,
        default=None,
        help="checkpoints of diffrax.RecursiveCheckpointAdjoint for the gradient "
        "(default: the library's adjoint, O(sqrt(max_steps)) checkpoints)",
    )
    parser.add_argument(
        "--single-thread",
        action="store_true",
        help=_common.SINGLE_THREAD_HELP,
    )
    args = parser.parse_args(argv)
    _common.report_pool(args.single_thread)
    q = args.quick
    n = args.n or (16 if q else 1024)
    n_scipy = args.n_scipy if args.n_scipy is not None else (2 if q else 8)
    n_grad = args.n_grad if args.n_grad is not None else (4 if q else 64)
    duration = args.duration or (40.0 if q else 400.0)
    n_scipy, n_grad = min(n_scipy, n), min(n_grad, n)
    bs = args.batch_size

    dev = jax.devices()[0]
    print(
        f"hsvjax {hj.__version__}, jax {jax.__version__}, diffrax/equinox on {dev.platform} "
        f"({dev.device_kind}), numpy {np.__version__}, scipy {scipy.__version__}, sympy {sp.__version__}; "
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs; {load()}"
    )
    print(
        f"parker_climb, {duration:g} s, FeedbackLinearization.parker2007 (default weights), hard "
        f"saturation; ensemble n = {n}, "
        f"seed = {args.seed}: +-{100 * REL:g} % uniform, one factor each on "
        + ", ".join(f"{k} ({'/'.join(v)})" if len(v) > 1 else f"{k}" for k, v in GROUPS.items())
    )
    print(
        f"solvers: JAX Tsit5 (diffrax, PID), scipy RK45; rtol = {RTOL:g}, atol = {ATOL:g} x per-state "
        "scale, max step 0.1 s, first step 0.01 s"
    )

    base = hj.presets.parker2007()
    scenario = hj.scenarios.get("parker_climb")
    if duration != scenario.duration:
        scenario = shortened(scenario, duration)
    ctrl = hj.controllers.FeedbackLinearization.parker2007(base)
    batch = ensemble(base, args.seed, n)

    # ---- sympy Lie derivatives and their check --------------------------------------------------
    nv_nominal = rm.NumpyVehicle.from_preset("parker2007")
    lie_fn, t_sym, t_lam = com_lie_functions(nv_nominal)
    xs, h_chk, names, sym_vals, jax_vals, rel = check_lie(lie_fn, ctrl, nv_nominal)
    print(f"\nCOM Lie derivatives by sympy: derivation {t_sym:.1f} s, lambdify (cse) {t_lam:.1f} s")
    print(
        f"  check against hsvjax lie_derivatives (Taylor-mode AD) at V = {xs[0]:g}, alpha = {xs[1]:g}, "
        f"theta = {xs[2]:g}, Q = {xs[3]:g}, Phi = {xs[4]:g}, Phi_dot = {xs[5]:g}, h = {h_chk:g}:"
    )
    for nm, s_, j_, r_ in zip(names, sym_vals, jax_vals, rel):
        print(f"    {nm:20s} sympy {s_: .15e}  jax {j_: .15e}  rel {r_:.1e}")
    ok_lie = bool(np.max(rel) <= 1e-9)
    print(
        f"  max relative difference {np.max(rel):.2e} (required <= 1e-9: {'PASS' if ok_lie else 'FAIL'})"
    )

    # ---- numpy reference generator check --------------------------------------------------------
    climb = NumpyClimb(scenario.reference)
    tchk = np.linspace(0.0, 400.0, 81)
    refs = hj.references.sample(scenario.reference, tchk)
    dV = max(abs(climb(t)[0] - float(v)) / float(v) for t, v in zip(tchk, refs.V))
    dg = max(abs(climb(t)[1] - float(g)) for t, g in zip(tchk, refs.gamma))
    print(f"  numpy climb commands vs the scenario's: max rel V {dV:.1e}, max |gamma| {dg:.1e} rad")

    # ---- JAX ensemble ---------------------------------------------------------------------------
    fwd = jax.jit(lambda v, c, s: hj.simulate_ensemble(v, c, s, batch_size=bs))
    print(f"\nJAX  hj.simulate_ensemble, n = {n}, batch_size = {bs}")
    compiled, t_low, t_comp, c_comp = aot(fwd, batch, ctrl, scenario)
    print(
        f"  trace+lower {t_low:6.1f} s, compile {t_comp:6.1f} s, together {t_low + t_comp:6.1f} s "
        f"(process CPU {c_comp:.1f} s) "
        f"(target <= {TARGET_COMPILE_S:g} s: {mark(t_low + t_comp <= TARGET_COMPILE_S)})"
    )
    res, t_run, c_run = timed(compiled, batch, ctrl, scenario)
    ok = np.asarray(res.ok)
    steps = np.asarray(res.num_steps)
    sps_jax = n / t_run
    print(
        f"  run {t_run:8.2f} s = {t_run / n:.4f} s per simulation = {sps_jax:8.3f} simulations/s "
        f"(process CPU time {c_run:.2f} s; {load()})"
    )
    print(
        f"  successful {ok.sum()} of {n}; solver steps per member min/median/max "
        f"{steps.min()}/{int(np.median(steps))}/{steps.max()}"
    )
    ts = np.asarray(res.ts[0])
    after = ts >= 20.0
    V, Vm = np.asarray(res.x.V), np.asarray(res.xc.ref_V[..., 0])
    g, gm = np.asarray(res.gamma), np.asarray(res.xc.ref_gamma[..., 0])
    if ok.any():
        eV = np.nanmax(np.abs(V - Vm)[ok][:, after] / V[ok][:, after]) if after.any() else np.nan
        eg = np.degrees(np.nanmax(np.abs(g - gm)[ok][:, after])) if after.any() else np.nan
        de = np.degrees(np.asarray(res.u.delta_e)[ok])
        print(
            f"  tracking over the successful members after 20 s: max |V - V_m|/V = {100 * eV:.4f} %, "
            f"max |gamma - gamma_m| = {eg:.4f} deg; delta_e in [{np.nanmin(de):.2f}, {np.nanmax(de):.2f}] deg"
        )
    print(f"  peak RSS so far (process-wide): {maxrss_mib():.0f} MiB")

    # ---- scipy loop -----------------------------------------------------------------------------
    Phi_lo, Phi_hi = float(base.Phi_min), float(base.Phi_max)
    de_lo, de_hi = float(base.de_min), float(base.de_max)
    if scenario.limits:
        lim = dict(scenario.limits)
        Phi_lo, Phi_hi = lim.get("Phi_min", Phi_lo), lim.get("Phi_max", Phi_hi)
        de_lo, de_hi = lim.get("de_min", de_lo), lim.get("de_max", de_hi)
    # Per-state scales of hj.simulate (plant, then the controller state) -> per-component atol.
    plant_names = rm.NumpyVehicle.state_names(nv_nominal, actuators=True)
    sc_plant = [STATE_SCALES[k.rstrip("0123456789")] for k in plant_names]
    xc_scale = ctrl.state_scale(None)
    sc_ctrl = np.concatenate([np.ravel(np.asarray(a)) for a in jax.tree_util.tree_leaves(xc_scale)])
    scale = np.concatenate([sc_plant, sc_ctrl])
    h0, qbar0 = float(scenario.condition.h), float(scenario.condition.qbar)

    print(f"\nscipy solve_ivp(RK45) member by member, first {n_scipy} members")
    per, cpu, nfev, dmax_V, dmax_g, dmax_x0, ok_scipy = [], [], [], [], [], [], []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for i in range(n_scipy):
            nv = rm.NumpyVehicle.from_hsvjax(member(batch, i))
            rhs = numpy_closed_loop(
                nv,
                lie_fn,
                ctrl.K_V,
                ctrl.K_gamma,
                ctrl.omega_ref,
                climb,
                (Phi_lo, Phi_hi, de_lo, de_hi),
            )
            y0 = numpy_initial_state(nv, h0, qbar0)
            s, c0 = time.perf_counter(), time.process_time()
            sol = scipy.integrate.solve_ivp(
                rhs,
                (0.0, duration),
                y0,
                method="RK45",
                t_eval=ts,
                rtol=RTOL,
                atol=ATOL * scale,
                max_step=scenario.max_step,
                first_step=0.01,
            )
            per.append(time.perf_counter() - s)
            cpu.append(time.process_time() - c0)
            nfev.append(sol.nfev)
            ok_scipy.append(sol.status == 0)
            # Agreement with the JAX run of the same member (initial trim and trajectory).
            x0j = np.array(
                [
                    float(np.asarray(getattr(res.x, k))[i, 0])
                    for k in ("h", "V", "alpha", "theta", "Q")
                ]
            )
            dmax_x0.append(np.max(np.abs(y0[:5] - x0j) / np.array(sc_plant[:5])))
            m = min(sol.y.shape[1], len(ts))
            dmax_V.append(np.nanmax(np.abs(sol.y[1, :m] - V[i, :m]) / V[i, :m]))
            dmax_g.append(np.degrees(np.nanmax(np.abs((sol.y[3, :m] - sol.y[2, :m]) - g[i, :m]))))
            print(
                f"  member {i}: {per[-1]:7.2f} s, {sol.nfev} RHS evaluations "
                f"({1e6 * per[-1] / sol.nfev:.0f} us each, solver included), status {sol.status}; "
                f"JAX {steps[i]} steps; |V - V_jax|/V <= {dmax_V[-1]:.1e}, "
                f"|gamma - gamma_jax| <= {dmax_g[-1]:.1e} deg"
            )
    t_sci = float(np.mean(per))
    sps_sci = 1.0 / t_sci
    print(
        f"  mean {t_sci:.2f} s per simulation = {sps_sci:.4f} simulations/s (process CPU "
        f"{np.mean(cpu):.2f} s per simulation; {load()}); successful "
        f"{sum(ok_scipy)} of {n_scipy}; trim vs JAX (scaled) <= {max(dmax_x0):.1e}"
    )
    # Where the numpy time goes, at the initial state of the last member.
    reps = 2000
    s = time.perf_counter()
    for _ in range(reps):
        nv.f(y0[:12], np.array([0.3, 0.2]), actuators=True)
    t_plant = (time.perf_counter() - s) / reps
    s = time.perf_counter()
    for _ in range(reps):
        lie_fn(*y0[[1, 2, 3, 4, 9, 10]], y0[0])
    t_liefn = (time.perf_counter() - s) / reps
    s = time.perf_counter()
    for k in range(reps):
        rhs(0.01 * k, y0)
    t_rhs = (time.perf_counter() - s) / reps
    print(
        f"  one numpy closed-loop RHS {1e6 * t_rhs:.0f} us (plant {1e6 * t_plant:.0f} us, "
        f"lambdified Lie derivatives {1e6 * t_liefn:.0f} us)"
    )
    ratio = sps_jax / sps_sci
    ratio_cpu = np.mean(cpu) / (c_run / n)
    print(
        f"\nsimulations per second: JAX {sps_jax:.3f}, scipy {sps_sci:.4f}; ratio {ratio:.1f}x "
        f"(target >= {TARGET_SPEEDUP:g}x: {mark(ratio >= TARGET_SPEEDUP)}); by process CPU time "
        f"per simulation {ratio_cpu:.1f}x"
    )
    print(f"  peak RSS so far (process-wide): {maxrss_mib():.0f} MiB")

    # ---- gradient of the ensemble-mean cost -----------------------------------------------------
    if not args.no_grad:
        gbatch = jax.tree_util.tree_map(lambda a: a[:n_grad], batch)
        gbs = min(bs, n_grad)

        def loss(gains, v, c, s):
            c = eqx.tree_at(lambda cc: (cc.K_V, cc.K_gamma), c, gains)
            r = hj.simulate_ensemble(v, c, s, batch_size=gbs, saturation="smooth", **adj)
            return jnp.mean(tracking_cost(r)), r.ok

        gains = (ctrl.K_V, ctrl.K_gamma)
        adj = (
            {}
            if args.checkpoints is None
            else dict(adjoint=diffrax.RecursiveCheckpointAdjoint(checkpoints=args.checkpoints))
        )
        print(
            f"\ngradient of J (mean of integral of squared normalised V, gamma errors) w.r.t. "
            f"(K_V, K_gamma), saturation = 'smooth', n_grad = {n_grad}"
            + (f" (smaller than n = {n})" if n_grad < n else "")
            + f", batch_size = {gbs}, adjoint "
            + (
                "library default (RecursiveCheckpointAdjoint)"
                if args.checkpoints is None
                else f"RecursiveCheckpointAdjoint(checkpoints={args.checkpoints})"
            )
        )
        fcomp, fl, fc, fcc = aot(jax.jit(loss), gains, gbatch, ctrl, scenario)
        (J, okg), t_f, c_f, all_f = timed_best(
            fcomp, gains, gbatch, ctrl, scenario, repeat=args.repeat_grad
        )
        print(
            f"  forward J:  trace+lower {fl:6.1f} s, compile {fc:6.1f} s (CPU {fcc:.1f} s); run {t_f:8.2f} s "
            f"(best of {', '.join(f'{x:.2f}' for x in all_f)}; "
            f"CPU {c_f:.2f} s); "
            f"J = {float(J):.6e}, successful {int(np.sum(okg))} of {n_grad}"
        )
        vg = jax.jit(jax.value_and_grad(loss, has_aux=True))
        gcomp, gl, gc, gcc = aot(vg, gains, gbatch, ctrl, scenario)
        ((Jg, _), grads), t_g, c_g, all_g = timed_best(
            gcomp, gains, gbatch, ctrl, scenario, repeat=args.repeat_grad
        )
        ratio_g = t_g / t_f
        print(
            f"  value_and_grad: trace+lower {gl:6.1f} s, compile {gc:6.1f} s (CPU {gcc:.1f} s) "
            f"(target <= {TARGET_COMPILE_S:g} s: {mark(gl + gc <= TARGET_COMPILE_S)}); run {t_g:8.2f} s "
            f"(best of {', '.join(f'{x:.2f}' for x in all_g)}; CPU {c_g:.2f} s; {load()})"
        )
        print(
            f"  J = {float(Jg):.6e}; dJ/dK_V = {np.array2string(np.asarray(grads[0]), precision=4)}, "
            f"dJ/dK_gamma = {np.array2string(np.asarray(grads[1]), precision=4)}"
        )
        # Sanity check of the gradient: central difference of J along the normalised gradient
        # (two more runs of the compiled forward J; no new compilation).
        flat = lambda tree: np.concatenate([np.ravel(np.asarray(x)) for x in tree])
        gnorm = float(np.linalg.norm(flat(grads)))
        eps = 1e-4 * float(np.linalg.norm(flat(gains)))
        shift = lambda sgn: tuple(g0 + sgn * eps * g1 / gnorm for g0, g1 in zip(gains, grads))
        Jp = float(jax.block_until_ready(fcomp(shift(1.0), gbatch, ctrl, scenario))[0])
        Jm = float(jax.block_until_ready(fcomp(shift(-1.0), gbatch, ctrl, scenario))[0])
        fd = (Jp - Jm) / (2.0 * eps)
        print(
            f"  check: dJ along the normalised gradient, reverse mode {gnorm:.6e}, central difference "
            f"(step {eps:.1e}) {fd:.6e}, relative difference {abs(fd - gnorm) / gnorm:.1e}"
        )
        print(
            f"  gradient / forward run time: {ratio_g:.2f} (target <= {TARGET_GRAD_RATIO:g}: "
            f"{mark(ratio_g <= TARGET_GRAD_RATIO)}); by process CPU time {c_g / c_f:.2f}; per member vs the hard-saturation forward ensemble: "
            f"{(t_g / n_grad) / (t_run / n):.2f}"
        )
        print(f"  peak RSS so far (process-wide): {maxrss_mib():.0f} MiB")

    print(f"\nsummary ({load()})")
    print(
        f"  simulations/s: JAX {sps_jax:.3f} (n = {n}), scipy {sps_sci:.4f} (n = {n_scipy}); "
        f"ratio {ratio:.1f}x (target >= {TARGET_SPEEDUP:g}x: {mark(ratio >= TARGET_SPEEDUP)}); "
        f"by CPU time {ratio_cpu:.1f}x"
    )
    print(
        f"  compile (trace+lower+compile) of the forward ensemble {t_low + t_comp:.1f} s wall, "
        f"{c_comp:.1f} s CPU "
        f"(target <= {TARGET_COMPILE_S:g} s: {mark(t_low + t_comp <= TARGET_COMPILE_S)})"
    )
    if not args.no_grad:
        print(
            f"  gradient / forward: {ratio_g:.2f} on n_grad = {n_grad} (target <= {TARGET_GRAD_RATIO:g}: "
            f"{mark(ratio_g <= TARGET_GRAD_RATIO)})"
        )
    print(f"  Lie-derivative check: max rel {np.max(rel):.1e} ({'PASS' if ok_lie else 'FAIL'})")
    print(
        f"  peak RSS (ru_maxrss, whole process: JAX, XLA compiles, sympy, scipy): {maxrss_mib():.0f} MiB"
    )


if __name__ == "__main__":
    main()
