"""Seed 000's studies: closed-loop linearization (S6, the k_ec sweep), the parameter-variation case
study (S7) and the time-history plots of its Figs. 5–7.

* :func:`closed_loop_linearization` — Jacobian linearization of plant + C1 controller about a trim,
  with the controller's reference model removed and the setpoints ``(V_ref, gamma_ref)`` as the
  inputs (seed 000 Fig. 11). The closed-loop state is the plant state (actuators included) and the
  two error integrals.
* :func:`kec_sweep` — S6: poles and transmission zeros of that closed loop (and of the open-loop
  airframe) for several canard gang gains ``k_ec``.
* :func:`parameter_variation` and :func:`stability_boundary` — S7: seed 000's climb (S1) flown on
  perturbed vehicles by the controller designed on the nominal one, and a bisection for the size of
  perturbation at which the loop is lost.
* :func:`plot_time_histories`, :func:`plot_tracking_errors`, :func:`plot_kec_sweep` — figures.

Seed 000's k_ec finding on our vehicles (see ``tests/test_studies.py``): the pitch zeros move
away from the imaginary axis as |k_ec| grows, as in the seed, but the closed-loop aeroelastic
(first-mode) pole loses, not gains, a little damping — our flexible couplings are weaker than the
seed's heave-coupled truth model.

Units: ft, ft/s, rad, rad/s, s (plots show angles in degrees).
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from . import atmosphere
from . import presets as _presets
from ._dynamics import STATE_SCALES, Inputs, dynamics, state_names
from ._linearize import Linearization, linearize
from ._simulate import SimResult, Simulation, simulate
from ._trim import FlightCondition, TrimPoint, trim
from ._vehicle import Vehicle
from ._zeros import PoleZero, poles_zeros
from .controllers.base import measure
from .controllers.feedback_linearization import FeedbackLinearization, FLState
from .references import Reference

__all__ = [
    "ClosedLoopModel", "closed_loop_model", "ClosedLoopLinearization", "closed_loop_linearization",
    "has_integral_action", "KecSweep", "kec_sweep", "VariationCase", "CASES", "ParameterVariation",
    "parameter_variation",
    "StabilityBoundary", "stability_boundary", "TrackingErrors", "tracking_errors", "loop_lost",
    "plot_time_histories", "plot_tracking_errors", "plot_kec_sweep",
]

NOMINAL_CONDITION = dict(h=85_000.0, V=7702.0808)  # seed 000's trim: Mach 7.85, qbar = 2000 psf


# --------------------------------------------------------------------------------------------
# Closed-loop linearization (S6)
# --------------------------------------------------------------------------------------------


class ClosedLoopModel(NamedTuple):
    """The closed loop of a plant and C1 with the reference model removed, as flat-array maps.

    ``field(z, r)`` is the closed-loop vector field and ``output(z, r)`` the output ``(V, gamma)``,
    with ``z`` the flattened closed-loop state (plant state in ``jax.flatten_util.ravel_pytree``
    order, then ``int_V``, ``int_gamma`` when the controller has integral action) and ``r`` the
    setpoints ``(V_ref [ft/s], gamma_ref [rad])``. ``z0``, ``r0`` are the closed-loop equilibrium
    at the trim (the plant sits at the trim; the integrators — or, without integral action, the
    setpoints — take the values that make the controller command the trim inputs).
    ``state_names`` names the entries of ``z``.
    """

    field: Callable
    output: Callable
    z0: jax.Array
    r0: jax.Array
    state_names: tuple


def _check_controller(ctrl):
    if not isinstance(ctrl, FeedbackLinearization):
        raise TypeError("The closed-loop linearization needs a FeedbackLinearization (C1) "
                        f"controller; got {type(ctrl).__name__}.")


def has_integral_action(ctrl: FeedbackLinearization) -> bool:
    """Whether a C1 controller has integral action (a non-zero integral gain in either chain).
    Needs concrete gains; raises ``ValueError`` under a transformation where they are traced."""
    try:
        kv, kg = np.asarray(ctrl.K_V), np.asarray(ctrl.K_gamma)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError) as err:
        raise ValueError("The controller's gains are traced: pass integral=True/False "
                         "explicitly.") from err
    return bool(np.any(kv[..., 3] != 0) or np.any(kg[..., 3] != 0))


def closed_loop_model(veh: Vehicle, ctrl: FeedbackLinearization, tp: TrimPoint, *,
                      scenario=None, integral: bool | None = None) -> ClosedLoopModel:
    """The closed loop of ``veh`` under the C1 controller ``ctrl`` about the trim ``tp``, with the
    reference model bypassed (see :class:`ClosedLoopModel`).

    The reference model is removed by evaluating the controller with its reference-model states
    pinned to the setpoint: value = setpoint, derivatives 0 (so ``V_ref''' = 0`` in the outer
    loop). The plant includes the actuator states of MODEL.md §7 unless ``scenario`` (a
    :class:`hsvjax.scenarios.Scenario`) says otherwise; the scenario's input limits are applied to
    the vehicle, but the model is the unsaturated one.

    ``integral`` (default: read from the gains, :func:`has_integral_action`) says whether the
    error integrals are closed-loop states; without integral action C1 stores a zero integral
    gain, the integrals do not feed back, and they are left out.

    Raises ``TypeError`` if ``ctrl`` is not a :class:`FeedbackLinearization` (other controllers
    keep their reference filters elsewhere) and ``ValueError`` if the plant lacks the actuator
    states C1 measures.
    """
    _check_controller(ctrl)
    if scenario is not None and not scenario.actuators:
        raise ValueError("C1 measures the fuel-actuator states (Phi, Phi_dot): linearize with a "
                         "plant that has actuators (a scenario with actuators=True).")
    integral = has_integral_action(ctrl) if integral is None else bool(integral)
    field, output, _, names = _closed_loop_parts(veh, ctrl, tp, scenario, integral)
    z0, r0 = _equilibrium(veh, ctrl, tp, scenario, integral)
    return ClosedLoopModel(field=field, output=output, z0=z0, r0=r0, state_names=names)


def _closed_loop_parts(veh, ctrl, tp, scenario, integral):
    """``(field, output, mismatch, state_names)`` of the closed loop (see closed_loop_model)."""
    canard_input = False if scenario is None else scenario.canard_input
    if scenario is not None:
        veh = scenario.apply_limits(veh)
    x0 = tp.state(phi_actuator=True, surface_actuators=True, canard_actuator=canard_input)
    x0_flat, unravel = ravel_pytree(x0)
    n = x0_flat.shape[0]
    zero = jnp.zeros_like(tp.x.V)

    def command(x, ints, r):
        xc = FLState(ref_V=jnp.stack([r[0], zero, zero]), ref_gamma=jnp.stack([r[1], zero, zero]),
                     int_V=ints[0], int_gamma=ints[1])
        ref = Reference(V=r[0], gamma=r[1], h=x.h, mach=atmosphere.mach(x.h, r[0]))
        u, xc_dot = ctrl.step(0.0, measure(ctrl, x), xc, ref)
        if canard_input and u.delta_c is None:
            u = Inputs(u.Phi, u.delta_e, jnp.zeros_like(u.delta_e))
        return u, xc_dot

    def split(z):
        x = unravel(z[:n])
        ints = z[n:] if integral else jnp.zeros(2)
        return x, ints

    def field(z, r):
        x, ints = split(z)
        u, xc_dot = command(x, ints, r)
        dx = ravel_pytree(dynamics(0.0, x, u, veh, saturation="none"))[0]
        if not integral:
            return dx
        return jnp.concatenate([dx, jnp.stack([xc_dot.int_V, xc_dot.int_gamma])])

    def output(z, r):
        x, _ = split(z)
        return jnp.stack([x.V, x.theta - x.alpha])

    u_trim = jnp.stack([tp.u.Phi, tp.u.delta_e])
    r_trim = jnp.stack([tp.x.V, tp.x.gamma])

    def mismatch(p):
        """Commands minus trim inputs at the trim state; ``p`` = integrator states (with
        integral action) or setpoint offsets (without). Returns also z0, r0 for that p."""
        ints, r = (p, r_trim) if integral else (jnp.zeros(2), r_trim + p)
        u, _ = command(x0, ints, r)
        z = jnp.concatenate([x0_flat, p]) if integral else x0_flat
        return jnp.stack([u.Phi, u.delta_e]) - u_trim, (z, r)

    names = state_names(x0) + (("int_V", "int_gamma") if integral else ())
    return field, output, mismatch, names


@eqx.filter_jit
def _equilibrium(veh, ctrl, tp, scenario, integral):
    # The commands are affine in the integrator states (with integral action) or in the setpoints
    # (without), so one Newton step on "commands = trim inputs" solves it exactly.
    _, _, mismatch, _ = _closed_loop_parts(veh, ctrl, tp, scenario, integral)
    m0, J, _ = jax.linearize(mismatch, jnp.zeros(2), has_aux=True)
    p = -jnp.linalg.solve(jax.vmap(J, out_axes=1)(jnp.eye(2)), m0)
    return mismatch(p)[1]


def closed_loop_linearization(veh: Vehicle, ctrl: FeedbackLinearization, tp: TrimPoint, *,
                              scenario=None, integral: bool | None = None) -> Linearization:
    """Jacobian linearization (forward-mode autodiff) of the plant under C1 about the trim ``tp``,
    reference model removed, setpoints as inputs — seed 000's Fig. 11 set-up.

    Arguments:
        veh: the plant (the vehicle trimmed in ``tp``; its ``k_ec`` gangs the canard).
        ctrl: a :class:`hsvjax.controllers.FeedbackLinearization` (designed on any vehicle).
        tp: the trim point (:func:`hsvjax.trim` of ``veh``).
        scenario: optional :class:`hsvjax.scenarios.Scenario` whose plant configuration and input
            limits are used (default: actuators of MODEL.md §7 on, no independent canard).
        integral: whether the error integrals are states (default: from the gains; give it
            explicitly when vmapping over controllers).

    Returns a :class:`ClosedLoopLinearization` (an :class:`hsvjax.Linearization`) with inputs
    ``("V_ref", "gamma_ref")`` (ft/s, rad), outputs ``("V", "gamma")``, states = plant states
    (``h, V, alpha, theta, Q, eta*, eta_dot*, Phi, Phi_dot, delta_e``) then ``int_V``,
    ``int_gamma`` (integral action only); ``x0``/``u0`` hold the closed-loop equilibrium and the setpoints there (see :func:`closed_loop_model`).
    Pass it to :func:`hsvjax.poles_zeros`. Jitted; vmappable over vehicles, controllers and
    trims (with ``integral`` given).
    """
    _check_controller(ctrl)
    integral = has_integral_action(ctrl) if integral is None else bool(integral)
    return _closed_loop_linearization(veh, ctrl, tp, scenario, integral)


class ClosedLoopLinearization(Linearization):
    """A :class:`hsvjax.Linearization` of a closed loop: the same fields, with typical magnitudes
    for the controller states (``int_V`` ~10 ft, ``int_gamma`` ~1e-3 rad s) and for the
    setpoint inputs (``V_ref`` ~100 ft/s, ``gamma_ref`` ~0.01 rad), so that
    :func:`hsvjax.poles_zeros` balances it well (and accepts the setpoint input names)."""

    def scales(self):
        table = {**STATE_SCALES, "int_V": 10.0, "int_gamma": 1e-3, "V_ref": 100.0,
                 "gamma_ref": 0.01, "gamma": 0.01}
        pick = lambda names: jnp.array([table.get(n, table.get(n.rstrip("0123456789"), 1.0))
                                        for n in names])
        return pick(self.state_names), pick(self.input_names), pick(self.output_names)


def _nearest(candidates, targets):
    """For each target, the candidate nearest to it (numpy)."""
    if candidates.size == 0:
        return np.full(np.shape(targets), np.nan + 0j)
    return np.array([candidates[np.argmin(np.abs(candidates - t))] if np.isfinite(t) else np.nan
                     for t in targets])


@eqx.filter_jit
def _closed_loop_linearization(veh, ctrl, tp, scenario, integral):
    model = closed_loop_model(veh, ctrl, tp, scenario=scenario, integral=integral)
    n = model.z0.shape[0]
    joint = lambda w: model.field(w[:n], w[n:])
    AB = jax.jacfwd(joint)(jnp.concatenate([model.z0, model.r0]))
    A, B = AB[:, :n], AB[:, n:]
    C = jax.jacfwd(model.output, argnums=0)(model.z0, model.r0)
    D = jax.jacfwd(model.output, argnums=1)(model.z0, model.r0)
    return ClosedLoopLinearization(A=A, B=B, C=C, D=D, state_names=model.state_names,
                                   input_names=("V_ref", "gamma_ref"), output_names=("V", "gamma"),
                                   x0=model.z0, u0=model.r0)


# --------------------------------------------------------------------------------------------
# S6: the k_ec sweep
# --------------------------------------------------------------------------------------------


class KecSweep(eqx.Module):
    """Result of :func:`kec_sweep`: for each canard gang gain ``k_ecs[i]`` the closed-loop poles
    and zeros (``closed_loop``, setpoints (V_ref, gamma_ref) → (V, gamma), C1 designed on that
    vehicle, reference model removed) and the open-loop ones of the airframe (``open_loop``,
    (Phi, delta_e) → (V, gamma), no actuator states). Both are :class:`hsvjax.PoleZero` with a
    leading axis over ``k_ecs``; :meth:`closed` / :meth:`open` pick one member.
    ``trims`` holds the trim points (batched), ``preset`` the vehicle's name."""

    k_ecs: jax.Array
    closed_loop: PoleZero
    open_loop: PoleZero
    trims: TrimPoint
    mode_omega: jax.Array  # natural frequencies of the vehicle's flexible modes (rad/s)
    preset: str = eqx.field(static=True, default="")

    def closed(self, i: int) -> PoleZero:
        """Closed-loop :class:`PoleZero` of member ``i``."""
        return jax.tree_util.tree_map(lambda a: a[i], self.closed_loop)

    def open(self, i: int) -> PoleZero:
        """Open-loop :class:`PoleZero` of member ``i``."""
        return jax.tree_util.tree_map(lambda a: a[i], self.open_loop)

    def pitch_zeros(self, *, closed: bool = False) -> np.ndarray:
        """The two pitch-dynamics zeros per k_ec, shape ``(n_kec, 2)``, sorted by real part.

        Of the finite zeros, the one at the origin (altitude) is dropped, then for each flexible
        mode the complex pair whose modulus is nearest the mode frequency (the flexible zeros); the
        two that remain are the pitch zeros (seed 000: a real pair nearly symmetric about the
        imaginary axis, the positive one non-minimum-phase; past k_ec ≈ -1.53 on our vehicles a
        lightly damped complex pair). ``closed=True`` returns the
        closed-loop zeros nearest those (state feedback leaves the plant's zeros in place; the
        closed loop adds the two integrator zeros, see :meth:`integrator_zeros`)."""
        omega = np.asarray(self.mode_omega)
        out = []
        for z, ok in zip(np.asarray(self.open_loop.zeros), np.asarray(self.open_loop.is_zero)):
            z = z[ok]
            z = z[np.abs(z) > 1e-6 * (1.0 + np.max(np.abs(z)))]
            for w in omega[::-1]:
                upper = np.flatnonzero(z.imag > 1e-9 * (1.0 + np.abs(z)))
                if upper.size == 0:
                    break
                j = upper[np.argmin(np.abs(np.abs(z[upper]) - w))]
                k = np.argmin(np.abs(z - np.conj(z[j])))
                z = np.delete(z, [j, k])
            z = z[np.argsort(-np.abs(z))][:2]
            out.append(np.sort_complex(np.pad(z, (0, 2 - z.size), constant_values=np.nan)))
        pitch = np.array(out)
        if not closed:
            return pitch
        cl = zip(np.asarray(self.closed_loop.zeros), np.asarray(self.closed_loop.is_zero), pitch)
        return np.array([_nearest(zc[okc], zp) for zc, okc, zp in cl])

    def integrator_zeros(self) -> np.ndarray:
        """The closed-loop zeros the outer loop's error integrators add (the closed-loop zeros not
        among the plant's own), shape ``(n_kec, 2)``."""
        out = []
        cl, ol = self.closed_loop, self.open_loop
        for zc, okc, zo, oko in zip(np.asarray(cl.zeros), np.asarray(cl.is_zero),
                                    np.asarray(ol.zeros), np.asarray(ol.is_zero)):
            zc, zo = zc[okc], zo[oko]
            d = np.min(np.abs(zc[:, None] - zo[None, :]), axis=1) / (1.0 + np.abs(zc))
            extra = zc[np.argsort(-d)][:2]
            out.append(np.sort_complex(extra))
        return np.array(out)

    def flexible_poles(self, *, closed: bool = True) -> np.ndarray:
        """Upper-half-plane poles nearest each flexible mode, shape ``(n_kec, n_modes)``:
        the closed-loop (or open-loop) aeroelastic modes."""
        pz = self.closed_loop if closed else self.open_loop
        omega = np.asarray(self.mode_omega)
        out = []
        for p in np.asarray(pz.poles):
            p = p[p.imag > 1.0]
            out.append([p[np.argmin(np.abs(np.abs(p) - w))] for w in omega])
        return np.array(out)

    def aeroelastic_mode(self, *, closed: bool = True, mode: int | None = None) -> np.ndarray:
        """The aeroelastic pole per k_ec (upper half plane), shape ``(n_kec,)``: that of flexible
        mode ``mode`` (0 = first bending mode, the one the loop acts on most), or with
        ``mode=None`` the least-damped one of :meth:`flexible_poles` (smallest ``-Re p / |p|``)."""
        p = self.flexible_poles(closed=closed)
        if mode is not None:
            return p[:, mode]
        zeta = -p.real / np.abs(p)
        return p[np.arange(p.shape[0]), np.argmin(zeta, axis=1)]


def _kec_member(veh, cond):
    tp = trim(veh, cond, throw=False)
    ctrl = FeedbackLinearization.from_seed(veh, integral=True)
    cl = poles_zeros(closed_loop_linearization(veh, ctrl, tp, integral=True))
    ol = poles_zeros(linearize(veh, tp, inputs=("Phi", "delta_e"), outputs=("V", "gamma")))
    return tp, cl, ol


def kec_sweep(veh: Vehicle | None = None, k_ecs=(0.0, -0.82, -1.2, -1.5), *,
              condition: FlightCondition | None = None) -> KecSweep:
    """S6 (seed 000 Fig. 11): closed-loop poles and zeros of C1 on ``veh`` for each canard gang
    gain in ``k_ecs``.

    For each ``k_ec`` the vehicle's ``k_ec`` is set (``eqx.tree_at``), the vehicle is trimmed at
    ``condition`` (default seed 000's: 85,000 ft, 7702.08 ft/s, level), C1 is designed on that
    vehicle with seed 000's weights and integral action (its COM folds the canard into c_e), and
    the closed loop (actuators on, reference model removed, setpoints as inputs) is linearized.

    Arguments:
        veh: the vehicle (default ``presets.parker2007()``, seed 000's own vehicle).
        k_ecs: the gang gains (seed 000: 0, -0.82, -1.2, -1.5).
        condition: the trim condition.

    Returns a :class:`KecSweep`. Raises ``ValueError`` if a trim fails.
    """
    veh = _presets.parker2007() if veh is None else veh
    cond = FlightCondition(**NOMINAL_CONDITION) if condition is None else condition
    k = jnp.asarray(k_ecs, dtype=float)
    if k.ndim != 1 or k.size == 0:
        raise ValueError("kec_sweep: k_ecs must be a non-empty 1-D sequence of gang gains.")
    members = [_kec_member(eqx.tree_at(lambda v: v.k_ec, veh, ki), cond) for ki in k]
    tp, cl, ol = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *members)
    bad = ~np.asarray(tp.converged)
    if bad.any():
        raise ValueError(f"kec_sweep: trim failed for k_ec = {np.asarray(k)[bad].tolist()}; choose "
                         "gang gains for which the vehicle trims at the condition.")
    return KecSweep(k_ecs=k, closed_loop=cl, open_loop=ol, trims=tp,
                    mode_omega=jnp.asarray(veh.omega), preset=getattr(veh, "name", "") or "")


# --------------------------------------------------------------------------------------------
# Tracking metrics
# --------------------------------------------------------------------------------------------


class TrackingErrors(NamedTuple):
    """Tracking metrics of one run over the valid samples after ``t_skip`` seconds.

    ``V_rel``/``gamma``: max ``|V - V_ref| / V`` and max ``|gamma - gamma_ref|`` (rad) against the
    scenario's raw commands ``res.ref``; ``V_rel_model``/``gamma_model`` the same against the
    reference-model output the controller tracks (``res.xc.ref_V[:, 0]``, ``ref_gamma[:, 0]``; NaN
    when the controller state has no reference model). ``delta_e`` (deg), ``Phi``, ``eta1``:
    ``(min, max)`` of the actual elevator, fuel ratio and first mode. ``t_end`` the time reached
    (s), ``ok`` whether the run was successful."""

    V_rel: float
    gamma: float
    V_rel_model: float
    gamma_model: float
    delta_e: tuple
    Phi: tuple
    eta1: tuple
    t_end: float
    ok: bool


def tracking_errors(res: Simulation, *, t_skip: float = 20.0) -> TrackingErrors:
    """:class:`TrackingErrors` of a single (unbatched) :class:`hsvjax.Simulation`; samples before
    ``t_skip`` s (the reference model's start-up) and after the end of a failed run are ignored.
    Raises ``ValueError`` for a batched result."""
    ts = np.asarray(res.ts)
    if ts.ndim != 1:
        raise ValueError("tracking_errors takes one simulation; index a batched result first.")
    keep = (ts >= t_skip) & np.asarray(res.valid)
    nanmax = lambda a: float(np.max(a[keep])) if keep.any() else float("nan")
    nan2 = (float("nan"), float("nan"))
    rng = lambda a: (float(np.min(a[keep])), float(np.max(a[keep]))) if keep.any() else nan2
    V = np.asarray(res.x.V)
    gamma = np.asarray(res.x.theta) - np.asarray(res.x.alpha)
    V_rel = nanmax(np.abs(V - np.asarray(res.ref.V)) / V)
    g_err = nanmax(np.abs(gamma - np.asarray(res.ref.gamma)))
    xc = res.xc
    if hasattr(xc, "ref_V") and hasattr(xc, "ref_gamma"):
        V_rel_m = nanmax(np.abs(V - np.asarray(xc.ref_V)[:, 0]) / V)
        g_m = nanmax(np.abs(gamma - np.asarray(xc.ref_gamma)[:, 0]))
    else:
        V_rel_m = g_m = float("nan")
    return TrackingErrors(
        V_rel=V_rel, gamma=g_err, V_rel_model=V_rel_m, gamma_model=g_m,
        delta_e=tuple(float(v) for v in np.degrees(rng(np.asarray(res.u.delta_e)))),
        Phi=rng(np.asarray(res.u.Phi)),
        eta1=rng(np.asarray(res.x.eta)[:, 0]), t_end=float(res.t_end),
        ok=bool(np.asarray(res.result == SimResult.successful)))


def loop_lost(res: Simulation, *, gamma_tol: float = np.radians(0.5), V_tol: float = 0.01,
              Q_tol: float = np.radians(2.0), t_skip: float = 20.0) -> bool:
    """Whether a run lost the loop: not successful (departed, or a diverging or violently
    oscillating run that exhausted the solver's step budget), tracking the controller's
    reference-model output worse than ``gamma_tol`` (rad) in gamma or ``V_tol`` (relative) in V,
    or pitching faster than ``Q_tol`` (rad/s; an aeroelastic limit cycle that the saturated
    elevator keeps bounded) after ``t_skip`` s. (S1's nominal run stays below 0.3 deg/s.)"""
    e = tracking_errors(res, t_skip=t_skip)
    if not e.ok:
        return True
    g, v = (e.gamma_model, e.V_rel_model) if np.isfinite(e.gamma_model) else (e.gamma, e.V_rel)
    keep = (np.asarray(res.ts) >= t_skip) & np.asarray(res.valid)
    q = float(np.max(np.abs(np.asarray(res.x.Q)[keep]))) if keep.any() else float("nan")
    return bool(not (g <= gamma_tol and v <= V_tol and q <= Q_tol))


# --------------------------------------------------------------------------------------------
# S7: parameter variation
# --------------------------------------------------------------------------------------------


class VariationCase(NamedTuple):
    """A plant perturbation: multiplicative factors on mass ``m``, pitch inertia ``Iyy``, the
    flexible-mode frequencies ``omega`` and damping ratios ``zeta`` (seed 000 varied m, I_yy and
    the vehicle length; MODEL.md §8 maps length onto the mode frequencies)."""

    name: str
    m: float = 1.0
    Iyy: float = 1.0
    omega: float = 1.0
    zeta: float = 1.0

    def apply(self, veh: Vehicle, scale: float = 1.0) -> Vehicle:
        """``veh`` with the perturbation applied at ``scale`` (0: nominal, 1: this case; each
        factor ``f`` becomes ``1 + scale (f - 1)``)."""
        f = lambda x: 1.0 + scale * (x - 1.0)
        return eqx.tree_at(lambda v: (v.m, v.Iyy, v.omega, v.zeta), veh,
                           (veh.m * f(self.m), veh.Iyy * f(self.Iyy), veh.omega * f(self.omega),
                            veh.zeta * f(self.zeta)))


CASES = (
    VariationCase("case 1: m, Iyy -5%", m=0.95, Iyy=0.95),
    VariationCase("case 2: m, Iyy +5%", m=1.05, Iyy=1.05),
    VariationCase("case 3: m, Iyy -20%, omega -40%", m=0.80, Iyy=0.80, omega=0.60),
)
"""S7's default cases: seed 000's Table 3 values are not available (SCENARIOS.md S7), so ±5 % on
m and I_yy, and an extreme case 3 — a lighter vehicle (fuel burned) with softer structure — that
loses the loop through a growing first-mode (aeroelastic) oscillation. (A *heavier* vehicle with
the same softer structure keeps the loop: the inertial coupling psi^2/I_yy shrinks.)"""


class ParameterVariation(NamedTuple):
    """Result of :func:`parameter_variation`: the nominal run, one :class:`hsvjax.Simulation` per
    case (``results``, same order as ``cases``), their :class:`TrackingErrors` and whether each lost
    the loop (:func:`loop_lost`)."""

    cases: tuple
    nominal: Simulation
    results: tuple
    errors: tuple
    nominal_errors: TrackingErrors
    lost: tuple


def _s7_setup(veh, ctrl, scenario):
    veh = _presets.parker2007() if veh is None else veh
    ctrl = FeedbackLinearization.from_seed(veh, integral=True) if ctrl is None else ctrl
    if scenario is None:
        from .scenarios import get as _get_scenario

        scenario = _get_scenario("parker_climb", veh)
    return veh, ctrl, scenario


def parameter_variation(veh: Vehicle | None = None, cases=CASES, *, ctrl=None, scenario=None,
                        **sim_kwargs) -> ParameterVariation:
    """S7 (seed 000's parameter-variation case study): fly S1 on perturbed plants with the
    controller designed on the nominal vehicle.

    Arguments:
        veh: the nominal vehicle (default ``presets.parker2007()``).
        cases: :class:`VariationCase` s (default :data:`CASES`: m and I_yy -5 %, +5 %, and case 3
            with m, I_yy -20 % and the mode frequencies -40 %).
        ctrl: the controller (default C1 ``from_seed(veh)`` with integral action, on the nominal
            vehicle).
        scenario: the scenario (default ``parker_climb``); reuse one object to share the compiled
            simulation.
        sim_kwargs: passed to :func:`hsvjax.simulate`.

    Every run starts trimmed on its own (perturbed) plant. Costs ``len(cases) + 1`` simulations
    (one compilation). Returns a :class:`ParameterVariation`. For where the loss of stability
    begins, see :func:`stability_boundary`.
    """
    veh, ctrl, scenario = _s7_setup(veh, ctrl, scenario)
    cases = tuple(cases)
    nominal = simulate(veh, ctrl, scenario, **sim_kwargs)
    results = tuple(simulate(c.apply(veh), ctrl, scenario, **sim_kwargs) for c in cases)
    return ParameterVariation(cases=cases, nominal=nominal, results=results,
                              errors=tuple(tracking_errors(r) for r in results),
                              nominal_errors=tracking_errors(nominal),
                              lost=tuple(loop_lost(r) for r in results))


class StabilityBoundary(NamedTuple):
    """Result of :func:`stability_boundary`: the loop holds at scale ``lo`` and is lost at ``hi``
    (the boundary lies in between); ``history`` lists ``(scale, lost, t_end, result message)`` of
    every run, in order."""

    case: VariationCase
    lo: float
    hi: float
    history: tuple

    def factors(self, scale: float) -> dict:
        """The perturbation factors at ``scale``."""
        f = lambda x: 1.0 + scale * (x - 1.0)
        c = self.case
        return dict(m=f(c.m), Iyy=f(c.Iyy), omega=f(c.omega), zeta=f(c.zeta))


def stability_boundary(veh: Vehicle | None = None, case: VariationCase = CASES[2], *, ctrl=None,
                       scenario=None, lo: float = 0.0, hi: float = 1.0, n_iter: int = 5,
                       check_ends: bool = True, **sim_kwargs) -> StabilityBoundary:
    """Bisection on the scale of ``case`` (0 = nominal, 1 = the full case) for the smallest
    perturbation that loses the loop (:func:`loop_lost`).

    Each step is one :func:`hsvjax.simulate` run of the scenario (default S1); ``n_iter`` steps
    narrow the bracket ``[lo, hi]`` by ``2**n_iter``. With ``check_ends`` the two ends are flown
    first (2 more runs) and ``ValueError`` is raised unless the loop holds at ``lo`` and is lost at
    ``hi``. Returns a :class:`StabilityBoundary`.
    """
    veh, ctrl, scenario = _s7_setup(veh, ctrl, scenario)
    history = []

    def lost_at(s):
        res = simulate(case.apply(veh, s), ctrl, scenario, **sim_kwargs)
        flag = loop_lost(res)
        history.append((float(s), flag, float(res.t_end), SimResult[res.result] or "successful"))
        return flag

    if check_ends:
        if lost_at(lo):
            raise ValueError(f"stability_boundary: the loop is already lost at scale lo = {lo}.")
        if not lost_at(hi):
            raise ValueError(f"stability_boundary: the loop still holds at scale hi = {hi}; "
                             "raise hi or choose a larger case.")
    for _ in range(int(n_iter)):
        mid = 0.5 * (lo + hi)
        if lost_at(mid):
            hi = mid
        else:
            lo = mid
    return StabilityBoundary(case=case, lo=float(lo), hi=float(hi), history=tuple(history))


# --------------------------------------------------------------------------------------------
# Plots
# --------------------------------------------------------------------------------------------

_PANELS = (  # (title, unit)
    ("V", "ft/s"), ("γ", "deg"), ("h", "ft"),
    ("α", "deg"), ("θ", "deg"), ("Q", "deg/s"),
    ("Φ", "-"), ("δe", "deg"), ("η", "-"),
)


def plot_time_histories(res: Simulation, *, axes=None, title=None, label=None, color=None,
                        references: bool = True):
    """Seed 000 Figs. 5–7 style time histories of one run: V, γ, h (references dashed), α, θ, Q,
    the actual fuel ratio Φ and elevator δe, and the flexible states η; angles in degrees.

    Arguments:
        res: a single :class:`hsvjax.Simulation`.
        axes: a 3×3 array of matplotlib Axes to draw on (e.g. from an earlier call, to overlay
            runs); a new figure is made when ``None``.
        title: figure title (suptitle).
        label: legend label of this run (e.g. ``"with integral action"``).
        color: line colour (default: the Axes' next colour).
        references: draw the scenario's raw commands (dashed) and the reference-model output
            the controller tracks (dotted) when the controller state has one.

    Returns the matplotlib Figure.
    """
    import matplotlib.pyplot as plt

    if axes is None:
        fig, axes = plt.subplots(3, 3, figsize=(13, 8.5), sharex=True)
    else:
        axes = np.asarray(axes)
        fig = axes.flat[0].figure
    axes = np.asarray(axes).reshape(3, 3)
    t = np.asarray(res.ts)
    valid = np.asarray(res.valid)
    mask = lambda a: np.where(valid.reshape((-1,) + (1,) * (np.ndim(a) - 1)), a, np.nan)
    x = res.x
    d = np.degrees
    series = [np.asarray(x.V), d(np.asarray(x.theta) - np.asarray(x.alpha)), np.asarray(x.h),
              d(np.asarray(x.alpha)), d(np.asarray(x.theta)), d(np.asarray(x.Q)),
              np.asarray(res.u.Phi), d(np.asarray(res.u.delta_e)), np.asarray(x.eta)]
    refs = {0: np.asarray(res.ref.V), 1: d(np.asarray(res.ref.gamma)), 2: np.asarray(res.ref.h)}
    model = {}
    if hasattr(res.xc, "ref_V"):
        model = {0: np.asarray(res.xc.ref_V)[:, 0], 1: d(np.asarray(res.xc.ref_gamma)[:, 0])}
    for k, (ax, (name, unit), y) in enumerate(zip(axes.flat, _PANELS, series)):
        y = mask(y)
        if y.ndim == 2:  # flexible modes
            lines = ax.plot(t, y, color=color, linewidth=1.0)
            for i, ln in enumerate(lines):
                ln.set_label(f"η{i + 1}" if label is None else f"{label}: η{i + 1}")
                if color is None and i > 0:
                    ln.set_linestyle(("-", "--", ":", "-.")[i % 4])
                    ln.set_color(lines[0].get_color())
        else:
            (ln,) = ax.plot(t, y, color=color, linewidth=1.2, label=label)
            if references and k in refs:
                ax.plot(t, refs[k], "--", color="0.35", linewidth=1.0, label="reference")
            if references and k in model:
                ax.plot(t, mask(model[k]), ":", color="0.55", linewidth=1.0,
                        label="reference model")
        ax.set_title(f"{name} ({unit})", fontsize="medium")
        ax.grid(True, linewidth=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("t (s)")
    for k in (1, 8):
        axes.flat[k].legend(fontsize="x-small", loc="best")
    if title is not None:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def plot_tracking_errors(res: Simulation, *, axes=None, label=None, model: bool = True):
    """Tracking errors of one run against time: ``V - V_ref`` (ft/s) and ``γ - γ_ref`` (deg),
    against the reference-model output (``model=True``, what C1 tracks) or the raw commands.
    ``axes``: two Axes (to overlay runs). Returns the Figure."""
    import matplotlib.pyplot as plt

    if axes is None:
        fig, axes = plt.subplots(1, 2, figsize=(12, 3.2), sharex=True)
    fig = np.asarray(axes).flat[0].figure
    t = np.asarray(res.ts)
    valid = np.asarray(res.valid)
    V = np.asarray(res.x.V)
    gamma = np.asarray(res.x.theta) - np.asarray(res.x.alpha)
    if model and hasattr(res.xc, "ref_V"):
        Vr, gr = np.asarray(res.xc.ref_V)[:, 0], np.asarray(res.xc.ref_gamma)[:, 0]
        what = "reference model"
    else:
        Vr, gr, what = np.asarray(res.ref.V), np.asarray(res.ref.gamma), "raw reference"
    ax1, ax2 = np.asarray(axes).flat
    ax1.plot(t, np.where(valid, V - Vr, np.nan), label=label)
    ax2.plot(t, np.where(valid, np.degrees(gamma - gr), np.nan), label=label)
    ax1.set_title(f"V − V_ref (ft/s), vs {what}", fontsize="medium")
    ax2.set_title(f"γ − γ_ref (deg), vs {what}", fontsize="medium")
    for ax in (ax1, ax2):
        ax.set_xlabel("t (s)")
        ax.grid(True, linewidth=0.3)
        if label is not None:
            ax.legend(fontsize="x-small")
    fig.tight_layout()
    return fig


def plot_kec_sweep(sweep: KecSweep, *, closed: bool = True, axes=None):
    """Seed 000 Fig. 11 style: one column per k_ec with two zoomed pole/zero maps
    (:func:`hsvjax.plotting.pzmap`), the flexible band (top: aeroelastic poles and flexible zeros,
    the first-bending aeroelastic mode marked) and the pitch region (bottom: the pitch zeros marked,
    the rigid and controller poles). ``closed=False`` draws the open-loop airframe instead.
    ``axes``: a 2×n array of Axes. Returns the Figure."""
    import matplotlib.pyplot as plt

    from .plotting import pzmap

    n = int(np.size(sweep.k_ecs))
    if axes is None:
        fig, axes = plt.subplots(2, n, figsize=(3.6 * n, 7.2), squeeze=False)
    axes = np.asarray(axes).reshape(2, n)
    fig = axes.flat[0].figure
    pz_all = sweep.closed_loop if closed else sweep.open_loop
    pitch = sweep.pitch_zeros(closed=closed)
    aero = sweep.aeroelastic_mode(closed=closed, mode=0)
    flex = sweep.flexible_poles(closed=closed)
    w_max = float(np.max(np.asarray(sweep.mode_omega)))
    re_min = float(np.min(flex.real))
    for i in range(n):
        pz = jax.tree_util.tree_map(lambda a: a[i], pz_all)
        k = float(np.asarray(sweep.k_ecs)[i])
        top, bottom = axes[0, i], axes[1, i]
        pzmap(pz, ax=top, zoom=(1.6 * re_min - 0.3, 0.6, 0.0, 1.12 * w_max), legend=(i == 0),
              title=f"k_ec = {k:g}: flexible band", color="C0")
        a = aero[i]
        zeta = -a.real / abs(a)
        top.annotate(f"aeroelastic mode (1st bending)\n{a.real:.3f} ± {a.imag:.2f}j, ζ = {zeta:.4f}",
                     xy=(a.real, a.imag),
                     xytext=(0.05, 0.62), textcoords="axes fraction",
                     fontsize="x-small", arrowprops=dict(arrowstyle="->", linewidth=0.7))
        p = pitch[i]
        P = float(np.nanmax(np.abs(p))) if np.any(np.isfinite(p)) else 5.0
        P = max(P, 2.0)
        pzmap(pz, ax=bottom, zoom=(-1.3 * P, 1.3 * P, -0.6 * P, 0.6 * P), legend=False,
              title="pitch zeros and rigid poles", color="C0")
        for zp in p[np.isfinite(p)]:
            bottom.annotate(f"{zp.real:+.2f}" + (f"{zp.imag:+.2f}j" if abs(zp.imag) > 1e-6 else ""),
                            xy=(zp.real, zp.imag), xytext=(zp.real, zp.imag + 0.25 * P),
                            ha="center", fontsize="x-small",
                            arrowprops=dict(arrowstyle="->", linewidth=0.7))
    what = "Closed loop, (V_ref, γ_ref) → (V, γ)" if closed else "Open loop, (Φ, δe) → (V, γ)"
    fig.suptitle(what + (f" — {sweep.preset}" if sweep.preset else ""))
    fig.tight_layout()
    return fig
