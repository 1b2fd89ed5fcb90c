"""Loop transfers of a controller on the plant, and the loops they close.

* :func:`loop_transfer` — the loop transfer of a controller from :mod:`hsvjax.controllers` on the
  plant of a scenario, broken at the plant input (the actuator commands) or at the plant output
  (the measurements the controller reads), as a :class:`LoopTransfer` (a square linear model in
  the *negative-feedback* convention: the loop closes as ``d = -L d``, so margins read as in
  python-control's ``stability_margins(L)``). Built by forward-mode autodiff of the same plant and
  controller the simulator integrates.
* :func:`loop_at_a_time` — the SISO loop ``i`` of a MIMO loop with the other loops closed.
* :func:`feedback` — the closed loop ``T = L (I + L)^-1`` of a loop (its ``A`` holds the
  closed-loop modes); :func:`sensitivity` — ``S = (I + L)^-1``.

The LTI maths these build on (frequency responses, singular values) is in
:mod:`hsvjax._frequency`. Every LAPACK call (the controller-state least squares, the inverses that
close loops) runs one matrix at a time under ``vmap`` (:mod:`hsvjax._linalg`).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

from . import _linalg, atmosphere
from ._dynamics import Inputs, dynamics, state_names, typical_scale
from ._frequency import _as_linear
from ._linearize import Linearization
from ._trim import TrimPoint, trim
from .controllers.base import Controller, measure
from .references import Reference

__all__ = [
    "LoopTransfer",
    "feedback",
    "loop_at_a_time",
    "loop_transfer",
    "sensitivity",
]


# --------------------------------------------------------------------------- loop transfers


class LoopTransfer(Linearization):
    """A loop transfer ``L`` (negative-feedback convention: the loop closes as ``d = -L d``)
    broken at ``location`` (``"input"``: actuator commands; ``"output"``: measurements). Inputs
    and outputs are the same channels. ``mismatch`` is what the controller commands at the
    operating point minus the trim input (zero when the controller holds the trim exactly)."""

    location: str = eqx.field(static=True, default="input")
    mismatch: jax.Array | None = None


def _inputs_vec(u: Inputs, canard: bool):
    vals = [u.Phi, u.delta_e] + (
        [u.delta_c if u.delta_c is not None else jnp.zeros_like(u.delta_e)] if canard else []
    )
    return jnp.stack(vals)


def loop_transfer(
    veh,
    ctrl: Controller,
    scenario,
    *,
    at: str = "input",
    tp: TrimPoint | None = None,
    solve_state: bool = True,
) -> LoopTransfer:
    """The loop transfer of ``ctrl`` on the plant of ``scenario``, broken at the plant input or
    output, linearized about the scenario's initial trim with the reference held at the trim.

    Arguments:
        veh: the plant vehicle (the scenario's input limits are applied; the model is the
            unsaturated one).
        ctrl: any :class:`hsvjax.controllers.Controller`.
        scenario: a :class:`hsvjax.scenarios.Scenario` (plant configuration: actuators, canard
            input; initial condition).
        at: ``"input"`` — break at the actuator commands (channels ``Phi_c``, ``delta_e_c``
            [, ``delta_c_c``] with actuators, else ``Phi``, ``delta_e``); ``"output"`` — break at
            the measurements the controller reads (one channel per measured state entry).
        tp: the trim point (default: :func:`hsvjax.trim` of the limited vehicle at the scenario's
            condition).
        solve_state: move the controller state from ``ctrl.init`` to the least-squares point
            where its derivative vanishes and it commands the trim inputs (sets error integrals
            such as those of Parker et al. 2007's feedback linearization); with ``False`` it stays
            at ``ctrl.init``.

    Returns a :class:`LoopTransfer`: states = plant states then ``xc<i>`` (flattened controller
    state), ``D = 0``. Jitted; vmappable over vehicles and controllers (pass ``tp`` batched too,
    or let it be computed inside). Raises ``ValueError`` for an unknown ``at``.
    """
    if at not in ("input", "output"):
        raise ValueError(f"loop_transfer: at must be 'input' or 'output', got {at!r}.")
    if not isinstance(ctrl, Controller):
        raise TypeError("loop_transfer: ctrl must be an hsvjax.controllers.Controller.")
    return _loop_transfer(veh, ctrl, scenario, at, tp, bool(solve_state))


@eqx.filter_jit
def _controller_output(ctrl, y_flat, xc_flat, ref0, y_like, xc_like, canard):
    """``(u, xc_dot)`` of ``ctrl`` as flat vectors, at the flat measurement ``y_flat`` and
    controller state ``xc_flat`` (``y_like``, ``xc_like``: pytrees of their layout). Jitted on
    its own: the loop transfer evaluates and differentiates it about ten times, and a nested
    jit with the same arguments is traced once (its derivatives' traces are reused too)."""
    unravel_y, unravel_c = ravel_pytree(y_like)[1], ravel_pytree(xc_like)[1]
    u, xc_dot = ctrl.step(0.0, unravel_y(y_flat), unravel_c(xc_flat), ref0)
    return _inputs_vec(u, canard), ravel_pytree(xc_dot)[0]


@eqx.filter_jit
def _loop_transfer(veh, ctrl, scenario, at, tp, solve_state):
    veh = scenario.apply_limits(veh)
    canard = bool(scenario.canard_input)
    if tp is None:
        tp = trim(veh, scenario.condition, throw=False, delta_c=0.0 if canard else None)
    act = bool(scenario.actuators)
    x0 = tp.state(phi_actuator=act, surface_actuators=act, canard_actuator=act and canard)
    x0_flat, unravel_x = ravel_pytree(x0)
    n_x = x0_flat.shape[0]
    ref0 = Reference(V=tp.x.V, gamma=tp.x.gamma, h=tp.x.h, mach=atmosphere.mach(tp.x.h, tp.x.V))
    xc_init = ctrl.init(tp, ref0)
    xc_flat0, _ = ravel_pytree(xc_init)
    n_c = xc_flat0.shape[0]
    sc = ravel_pytree(ctrl.state_scale(xc_init))[0] if n_c else jnp.ones(0)
    u_trim_in = Inputs(
        tp.u.Phi,
        tp.u.delta_e,
        (tp.u.delta_c if tp.u.delta_c is not None else jnp.zeros_like(tp.u.delta_e))
        if canard
        else None,
    )
    u_trim = _inputs_vec(u_trim_in, canard)
    su = jnp.array([0.1, 0.01, 0.01][: u_trim.shape[0]])

    y0_state = measure(ctrl, x0)
    y0_flat, _ = ravel_pytree(y0_state)

    def ctrl_out(y_flat, xc_flat):
        return _controller_output(ctrl, y_flat, xc_flat, ref0, y0_state, xc_init, canard)

    if solve_state and n_c:

        def resid(p):
            u, xcd = ctrl_out(y0_flat, xc_flat0 + sc * p)
            return jnp.concatenate([xcd / sc, (u - u_trim) / su])

        p = jnp.zeros(n_c)
        for _ in range(3):  # the laws are affine (or nearly) in their states: Gauss-Newton
            J = jax.jacfwd(resid)(p)
            p = p - _linalg.lstsq(J, resid(p))
        xc0 = xc_flat0 + sc * p
    else:
        xc0 = xc_flat0
    u_c0, _ = ctrl_out(y0_flat, xc0)

    def plant(xf, u_vec):
        vals = {"Phi": u_vec[0], "delta_e": u_vec[1], "delta_c": u_vec[2] if canard else None}
        return ravel_pytree(dynamics(0.0, unravel_x(xf), Inputs(**vals), veh, saturation="none"))[0]

    def meas(xf):
        return ravel_pytree(measure(ctrl, unravel_x(xf)))[0]

    w0 = jnp.concatenate([x0_flat, xc0])
    if at == "input":
        # inject at the plant input: u_plant = u_trim + d; output: the controller's command
        def field(w, d):
            xf, xc = w[:n_x], w[n_x:]
            _, xcd = ctrl_out(meas(xf), xc)
            return jnp.concatenate([plant(xf, u_trim + d), xcd])

        def out(w):
            u, _ = ctrl_out(meas(w[:n_x]), w[n_x:])
            return u

        names_in = tuple(
            n + "_c" if act else n for n in ("Phi", "delta_e", "delta_c")[: u_trim.shape[0]]
        )
        m = u_trim.shape[0]
    else:
        # inject at the controller input: y_ctrl = y0 + d; output: the plant's measurement
        def field(w, d):
            xf, xc = w[:n_x], w[n_x:]
            u, xcd = ctrl_out(y0_flat + d, xc)
            return jnp.concatenate([plant(xf, u), xcd])

        def out(w):
            return meas(w[:n_x])

        names_in = state_names(y0_state)
        m = y0_flat.shape[0]
    d0 = jnp.zeros(m)
    A, B = jax.jacfwd(field, argnums=(0, 1))(w0, d0)
    C = jax.jacfwd(out)(w0)
    # negative-feedback convention: L = -(broken-loop transfer d -> returned signal)
    names = state_names(x0) + tuple(f"xc{i + 1}" for i in range(n_c))
    sx = jnp.concatenate([jnp.array([typical_scale(n) for n in state_names(x0)]), sc])
    su = jnp.array([typical_scale(n) for n in names_in])
    return LoopTransfer(
        A=A,
        B=B,
        C=-C,
        D=jnp.zeros((m, m)),
        state_names=names,
        state_scales=sx,
        input_scales=su,
        output_scales=su,
        input_names=tuple(names_in),
        output_names=tuple(names_in),
        x0=w0,
        u0=u_trim if at == "input" else y0_flat,
        location=at,
        mismatch=u_c0 - u_trim,
    )


def _select(sys, rows, cols):
    return sys.C[..., rows, :], sys.D[..., rows, :][..., :, cols]


def loop_at_a_time(L, i: int) -> Linearization:
    """The SISO loop transfer seen at channel ``i`` of the square loop ``L`` (negative-feedback
    convention) with every other loop closed: ``L_i = -(e_i^T (broken at i) e_i)``. Returns a
    :class:`hsvjax.Linearization` (1 x 1) with the same states. Raises ``ValueError`` for a
    non-square loop or ``i`` out of range."""
    A, B, C, D = _as_linear(L, "loop_at_a_time")
    m = B.shape[-1]
    if C.shape[-2] != m:
        raise ValueError(
            f"loop_at_a_time: the loop must be square, got {C.shape[-2]} outputs and {m} inputs."
        )
    if not 0 <= int(i) < m:
        raise ValueError(f"loop_at_a_time: loop index {i} out of range for {m} loops.")
    i = int(i)
    o = [k for k in range(m) if k != i]
    names = tuple(getattr(L, "input_names", ())) or tuple(f"u{k}" for k in range(m))
    sx = getattr(L, "state_scales", None)
    if not o:
        return Linearization(
            A=A,
            B=B,
            C=C,
            D=D,
            state_names=tuple(L.state_names),
            input_names=(names[i],),
            output_names=(names[i],),
            x0=L.x0,
            u0=L.u0,
            state_scales=sx,
        )
    Bi, Bo = B[..., :, [i]], B[..., :, o]
    Ci, Co = C[..., [i], :], C[..., o, :]
    Dii = D[..., [i], :][..., [i]]
    Dio = D[..., [i], :][..., o]
    Doi = D[..., o, :][..., [i]]
    Doo = D[..., o, :][..., o]
    # the other loops closed with negative feedback: d_o = -y_o
    M = _linalg.inv(jnp.eye(len(o)) + Doo)
    A_i = A - Bo @ M @ Co
    B_i = Bi - Bo @ M @ Doi
    C_i = Ci - Dio @ M @ Co
    D_i = Dii - Dio @ M @ Doi
    return Linearization(
        A=A_i,
        B=B_i,
        C=C_i,
        D=D_i,
        state_names=tuple(L.state_names),
        input_names=(names[i],),
        output_names=(names[i],),
        x0=L.x0,
        u0=jnp.asarray(L.u0)[..., [i]],
        state_scales=sx,
    )


def feedback(L) -> Linearization:
    """The closed loop ``T = L (I + L)^-1`` of a square loop (negative feedback, a reference
    added at the break point). Its ``A`` is the closed-loop state matrix (see
    :func:`hsvjax.modal_damping`)."""
    A, B, C, D = _as_linear(L, "feedback")
    m = B.shape[-1]
    M = _linalg.inv(jnp.eye(m) + D)
    names = tuple(getattr(L, "input_names", ()))
    return Linearization(
        A=A - B @ M @ C,
        B=B @ M,
        C=C - D @ M @ C,
        D=D @ M,
        state_names=tuple(L.state_names),
        input_names=names,
        output_names=names,
        x0=L.x0,
        u0=L.u0,
        state_scales=getattr(L, "state_scales", None),
    )


def sensitivity(L) -> Linearization:
    """The sensitivity ``S = (I + L)^-1`` of a square loop (``S = I - T``)."""
    T = feedback(L)
    m = T.B.shape[-1]
    return Linearization(
        A=T.A,
        B=T.B,
        C=-T.C,
        D=jnp.eye(m) - T.D,
        state_names=T.state_names,
        input_names=T.input_names,
        output_names=T.output_names,
        x0=T.x0,
        u0=T.u0,
        state_scales=T.state_scales,
    )
