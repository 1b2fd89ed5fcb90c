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
* :func:`plot_time_histories`, :func:`plot_kec_sweep` — figures.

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
from ._dynamics import Inputs, dynamics, state_names
from ._linearize import Linearization, linearize
from ._simulate import SimResult, Simulation, simulate
from ._trim import FlightCondition, TrimPoint, trim
from ._vehicle import Vehicle
from ._zeros import PoleZero, poles_zeros
from .controllers.base import measure
from .controllers.feedback_linearization import FeedbackLinearization, FLState
from .references import Reference

__all__ = [
    "ClosedLoopModel", "closed_loop_model", "closed_loop_linearization", "KecSweep", "kec_sweep",
    "VariationCase", "ParameterVariation", "parameter_variation", "stability_boundary",
    "StabilityBoundary", "tracking_errors", "TrackingErrors", "plot_time_histories",
    "plot_kec_sweep",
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


def closed_loop_model(veh: Vehicle, ctrl: FeedbackLinearization, tp: TrimPoint, *,
                      scenario=None) -> ClosedLoopModel:
    """The closed loop of ``veh`` under the C1 controller ``ctrl`` about the trim ``tp``, with the
    reference model bypassed (see :class:`ClosedLoopModel`).

    The reference model is removed by evaluating the controller with its reference-model states
    pinned to the setpoint: value = setpoint, derivatives 0 (so ``V_ref''' = 0`` in the outer
    loop). The plant includes the actuator states of MODEL.md §7 unless ``scenario`` (a
    :class:`hsvjax.scenarios.Scenario`) says otherwise; the scenario's input limits are applied to
    the vehicle, but the model is the unsaturated one.

    Raises ``TypeError`` if ``ctrl`` is not a :class:`FeedbackLinearization` (other controllers
    keep their reference filters elsewhere) and ``ValueError`` if the plant lacks the actuator
    states C1 measures.
    """
    if not isinstance(ctrl, FeedbackLinearization):
        raise TypeError("closed_loop_model: ctrl must be a FeedbackLinearization (C1) controller; "
                        f"got {type(ctrl).__name__}.")
    actuators = True if scenario is None else scenario.actuators
    canard_input = False if scenario is None else scenario.canard_input
    if not actuators:
        raise ValueError("C1 measures the fuel-actuator states (Phi, Phi_dot): linearize with a "
                         "plant that has actuators (a scenario with actuators=True).")
    if scenario is not None:
        veh = scenario.apply_limits(veh)
    x0 = tp.state(phi_actuator=True, surface_actuators=True, canard_actuator=canard_input)
    x0_flat, unravel = ravel_pytree(x0)
    n = x0_flat.shape[0]
    integral = ctrl.integral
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

    # Equilibrium: the commands are affine in the integrator states (with integral action) or in
    # the setpoints (without), so one Newton step on "commands = trim inputs" solves it exactly.
    u_trim = jnp.stack([tp.u.Phi, tp.u.delta_e])
    r_trim = jnp.stack([tp.x.V, tp.x.gamma])

    def mismatch(p):
        ints, r = (p, r_trim) if integral else (jnp.zeros(2), r_trim + p)
        u, _ = command(x0, ints, r)
        return jnp.stack([u.Phi, u.delta_e]) - u_trim

    m0, J = jax.linearize(mismatch, jnp.zeros(2))
    p = -jnp.linalg.solve(jax.vmap(J, out_axes=1)(jnp.eye(2)), m0)
    if integral:
        z0, r0 = jnp.concatenate([x0_flat, p]), r_trim
        names = state_names(x0) + ("int_V", "int_gamma")
    else:
        z0, r0 = x0_flat, r_trim + p
        names = state_names(x0)
    return ClosedLoopModel(field=field, output=output, z0=z0, r0=r0, state_names=names)


@eqx.filter_jit
def closed_loop_linearization(veh: Vehicle, ctrl: FeedbackLinearization, tp: TrimPoint, *,
                              scenario=None) -> Linearization:
    """Jacobian linearization (forward-mode autodiff) of the plant under C1 about the trim ``tp``,
    reference model removed, setpoints as inputs — seed 000's Fig. 11 set-up.

    Arguments:
        veh: the plant (the vehicle trimmed in ``tp``; its ``k_ec`` gangs the canard).
        ctrl: a :class:`hsvjax.controllers.FeedbackLinearization` (designed on any vehicle).
        tp: the trim point (:func:`hsvjax.trim` of ``veh``).
        scenario: optional :class:`hsvjax.scenarios.Scenario` whose plant configuration and input
            limits are used (default: actuators of MODEL.md §7 on, no independent canard).

    Returns an :class:`hsvjax.Linearization` with inputs ``("V_ref", "gamma_ref")`` (ft/s, rad),
    outputs ``("V", "gamma")``, states = plant states (``h, V, alpha, theta, Q, eta*, eta_dot*,
    Phi, Phi_dot, delta_e``) then ``int_V``, ``int_gamma`` (integral action only); ``x0``/``u0``
    hold the closed-loop equilibrium and the setpoints there (see :func:`closed_loop_model`).
    Pass it to :func:`hsvjax.poles_zeros`. Vmappable over vehicles/controllers/trims.
    """
    model = closed_loop_model(veh, ctrl, tp, scenario=scenario)
    n = model.z0.shape[0]
    joint = lambda w: model.field(w[:n], w[n:])
    AB = jax.jacfwd(joint)(jnp.concatenate([model.z0, model.r0]))
    A, B = AB[:, :n], AB[:, n:]
    C = jax.jacfwd(model.output, argnums=0)(model.z0, model.r0)
    D = jax.jacfwd(model.output, argnums=1)(model.z0, model.r0)
    return Linearization(A=A, B=B, C=C, D=D, state_names=model.state_names,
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
        """The two pitch-dynamics zeros per k_ec, shape ``(n_kec, 2)`` sorted by real part: the
        finite zeros below the flexible band (modulus under half the lowest mode frequency) that
        are neither the altitude zero at the origin nor (closed loop) the two integrator zeros —
        i.e. the two zeros of largest modulus in that band. Seed 000: a real pair symmetric about
        the imaginary axis, whose positive member is the non-minimum-phase zero."""
        pz = self.closed_loop if closed else self.open_loop
        out = []
        w_lo = 0.5 * float(np.min(np.asarray(self.mode_omega)))
        for z, ok in zip(np.asarray(pz.zeros), np.asarray(pz.is_zero)):
            z = z[ok]
            band = z[(np.abs(z) < w_lo) & (np.abs(z) > 1e-6)]
            band = band[np.argsort(-np.abs(band))][:2]
            if band.size < 2:  # the pair left the band (e.g. a very large |k_ec|): take the largest
                rest = z[np.abs(z.imag) < 1e-9 * (1 + np.abs(z))]
                band = rest[np.argsort(-np.abs(rest))][:2]
            out.append(band[np.argsort(band.real)])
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

    def aeroelastic_mode(self, *, closed: bool = True) -> np.ndarray:
        """The least-damped flexible (aeroelastic) pole per k_ec (largest damping-ratio margin
        lost: smallest ``-Re p / |p|``), upper half plane, shape ``(n_kec,)``."""
        p = self.flexible_poles(closed=closed)
        zeta = -p.real / np.abs(p)
        return p[np.arange(p.shape[0]), np.argmin(zeta, axis=1)]


@eqx.filter_jit
def _kec_member(veh, cond):
    tp = trim(veh, cond, throw=False)
    ctrl = FeedbackLinearization.from_seed(veh, integral=True)
    cl = poles_zeros(closed_loop_linearization(veh, ctrl, tp))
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
