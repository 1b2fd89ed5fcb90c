"""Closed-loop linearization of a plant under the feedback-linearizing controller.

:func:`closed_loop_linearization` is the Jacobian linearization (forward-mode autodiff) of plant +
:class:`hsvjax.controllers.FeedbackLinearization` about a trim, with the controller's reference
model removed and the setpoints ``(V_ref, gamma_ref)`` as the inputs (the set-up of Parker et al.
2007, Fig. 11). The closed-loop state is the plant state (actuators included) and the two error
integrals. :func:`closed_loop_model` gives the closed-loop vector field itself.

Units: ft, ft/s, rad, rad/s, s.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from . import _linalg, atmosphere
from ._dynamics import Inputs, dynamics, state_names
from ._linearize import Linearization
from ._trim import TrimPoint
from ._vehicle import Vehicle
from .controllers.base import measure
from .controllers.feedback_linearization import FeedbackLinearization, FLState
from .references import Reference

__all__ = [
    "ClosedLoopModel",
    "closed_loop_model",
    "closed_loop_linearization",
    "has_integral_action",
]


class ClosedLoopModel(NamedTuple):
    """The closed loop of a plant and feedback linearization with the reference model removed, as flat-array maps.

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
        raise TypeError(
            "The closed-loop linearization needs a FeedbackLinearization "
            f"controller; got {type(ctrl).__name__}."
        )


def has_integral_action(ctrl: FeedbackLinearization) -> bool:
    """Whether a feedback linearization controller has integral action (a non-zero integral gain in either chain).
    Needs concrete gains; raises ``ValueError`` under a transformation where they are traced."""
    if any(isinstance(k, jax.core.Tracer) for k in (ctrl.K_V, ctrl.K_gamma)):
        raise ValueError("The controller's gains are traced: pass integral=True/False explicitly.")
    kv, kg = np.asarray(ctrl.K_V), np.asarray(ctrl.K_gamma)
    return bool(np.any(kv[..., 3] != 0) or np.any(kg[..., 3] != 0))


def closed_loop_model(
    veh: Vehicle,
    ctrl: FeedbackLinearization,
    tp: TrimPoint,
    *,
    scenario=None,
    integral: bool | None = None,
) -> ClosedLoopModel:
    """The closed loop of ``veh`` under the feedback linearization controller ``ctrl`` about the trim ``tp``, with the
    reference model bypassed (see :class:`ClosedLoopModel`).

    The reference model is removed by evaluating the controller with its reference-model states
    pinned to the setpoint: value = setpoint, derivatives 0 (so ``V_ref''' = 0`` in the outer
    loop). The plant includes the actuator states (docs/model.md#actuators-and-limits) unless ``scenario`` (a
    :class:`hsvjax.scenarios.Scenario`) says otherwise; the scenario's input limits are applied to
    the vehicle, but the model is the unsaturated one.

    ``integral`` (default: read from the gains, :func:`has_integral_action`) says whether the
    error integrals are closed-loop states; without integral action feedback linearization stores a zero integral
    gain, the integrals do not feed back, and they are left out.

    Raises ``TypeError`` if ``ctrl`` is not a :class:`FeedbackLinearization` (other controllers
    keep their reference filters elsewhere) and ``ValueError`` if the plant lacks the actuator
    states feedback linearization measures.
    """
    _check_controller(ctrl)
    if scenario is not None and not scenario.actuators:
        raise ValueError(
            "The feedback linearization measures the fuel-actuator states (Phi, Phi_dot): linearize with a "
            "plant that has actuators (a scenario with actuators=True)."
        )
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
        xc = FLState(
            ref_V=jnp.stack([r[0], zero, zero]),
            ref_gamma=jnp.stack([r[1], zero, zero]),
            int_V=ints[0],
            int_gamma=ints[1],
        )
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
    p = -_linalg.solve(jax.vmap(J, out_axes=1)(jnp.eye(2)), m0[:, None])[:, 0]
    return mismatch(p)[1]


def closed_loop_linearization(
    veh: Vehicle,
    ctrl: FeedbackLinearization,
    tp: TrimPoint,
    *,
    scenario=None,
    integral: bool | None = None,
) -> Linearization:
    """Jacobian linearization (forward-mode autodiff) of the plant under feedback linearization about the trim ``tp``,
    reference model removed, setpoints as inputs — the set-up of Parker et al. 2007, Fig. 11.

    Arguments:
        veh: the plant (the vehicle trimmed in ``tp``; its ``k_ec`` gangs the canard).
        ctrl: a :class:`hsvjax.controllers.FeedbackLinearization` (designed on any vehicle).
        tp: the trim point (:func:`hsvjax.trim` of ``veh``).
        scenario: optional :class:`hsvjax.scenarios.Scenario` whose plant configuration and input
            limits are used (default: actuators on, no independent canard).
        integral: whether the error integrals are states (default: from the gains; give it
            explicitly when vmapping over controllers).

    Returns an :class:`hsvjax.Linearization` with inputs
    ``("V_ref", "gamma_ref")`` (ft/s, rad), outputs ``("V", "gamma")``, states = plant states
    (``h, V, alpha, theta, Q, eta*, eta_dot*, Phi, Phi_dot, delta_e``) then ``int_V``,
    ``int_gamma`` (integral action only); ``x0``/``u0`` hold the closed-loop equilibrium and the setpoints there (see :func:`closed_loop_model`).
    Pass it to :func:`hsvjax.poles_zeros`. Jitted; vmappable over vehicles, controllers and
    trims (with ``integral`` given).
    """
    _check_controller(ctrl)
    integral = has_integral_action(ctrl) if integral is None else bool(integral)
    return _closed_loop_linearization(veh, ctrl, tp, scenario, integral)


@eqx.filter_jit
def _closed_loop_linearization(veh, ctrl, tp, scenario, integral):
    model = closed_loop_model(veh, ctrl, tp, scenario=scenario, integral=integral)
    n = model.z0.shape[0]
    joint = lambda w: model.field(w[:n], w[n:])
    AB = jax.jacfwd(joint)(jnp.concatenate([model.z0, model.r0]))
    A, B = AB[:, :n], AB[:, n:]
    C = jax.jacfwd(model.output, argnums=0)(model.z0, model.r0)
    D = jax.jacfwd(model.output, argnums=1)(model.z0, model.r0)
    return Linearization(
        A=A,
        B=B,
        C=C,
        D=D,
        state_names=model.state_names,
        input_names=("V_ref", "gamma_ref"),
        output_names=("V", "gamma"),
        x0=model.z0,
        u0=model.r0,
    )
