"""Parker et al.'s approximate feedback linearization with an LQR outer loop.

Inner loop on the control-oriented model (COM, :mod:`hsvjax._com`) with *nominal* coefficients:

    [Phi_c, delta_e]^T = A(x)^-1 ([u_V - L_f^3 V, u_gamma - L_f^3 gamma]^T),
    A(x) = [[L_Phic L_f^2 V, L_de L_f^2 V], [L_Phic L_f^2 gamma, L_de L_f^2 gamma]]

The Lie derivatives come from nested forward-mode automatic differentiation of the COM vector
field (no hand algebra; Taylor-mode jet for the higher derivatives). The outer loop is one LQR per output chain on
``(e, e', e'', int e)`` (or ``(e, e', e'')`` without integral action, stored with a zero
integral gain):

    u_V = V_ref''' - K_V [V - V_ref, L_f V - V_ref', L_f^2 V - V_ref'', int (V - V_ref)]

with Parker et al.'s weights Q_V = diag(10, 1, 1, 1), R_V = 1, Q_gamma = I, R_gamma = 0.1. The
commands pass through the reference model (triple real pole at ``omega_ref`` rad/s) that supplies
the reference derivatives. Controller state: reference-model states of V and gamma (3 each) and
the two error integrals.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jax.experimental import jet

from .._com import com_rhs, com_vehicle
from .._dynamics import Inputs
from .._riccati import lqr
from .._vehicle import Vehicle
from ..references import ReferenceModel
from .base import Controller


class FLState(eqx.Module):
    """Controller state of the feedback linearization: reference models (value, 1st, 2nd derivative) and error integrals."""

    ref_V: jax.Array
    ref_gamma: jax.Array
    int_V: jax.Array
    int_gamma: jax.Array


def chain_lqr(Qw, R, integral: bool):
    """LQR gain of the output-error chain e''' = v on (e, e', e'' [, int e])."""
    if integral:
        A = jnp.array([[0.0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 0], [1, 0, 0, 0]])
        B = jnp.array([[0.0], [0], [1], [0]])
    else:
        A = jnp.array([[0.0, 1, 0], [0, 0, 1], [0, 0, 0]])
        B = jnp.array([[0.0], [0], [1]])
    K, _ = lqr(
        A, B, jnp.diag(jnp.asarray(Qw, dtype=float)), jnp.atleast_2d(jnp.asarray(R, dtype=float))
    )
    return K[0]


def lie_derivatives(veh_com: Vehicle, xc, h):
    """Lie derivatives of the COM outputs (V, gamma): returns ``(Lf, A)`` with
    ``Lf = [[V, L_f V, L_f^2 V, L_f^3 V], [gamma, ...]]`` and the 2x2 decoupling matrix A
    (columns Phi_c, delta_e), by automatic differentiation of :func:`hsvjax._com.com_rhs`.

    Both outputs are linear in the COM state (``V = x[0]``, ``gamma = x[2] - x[1]``), so
    ``L_f^k y = c . x^(k)`` where ``x^(k)`` are the time derivatives of the state along the
    unforced flow ``x' = f(x)``; these come from Taylor-mode AD (``jax.experimental.jet``, the
    compact form of nested JVPs). ``L_g L_f^2 y = c . (d x''/dx) g`` is a JVP of the second
    derivative along the (constant) input vector fields ``g``.
    """
    zero_u = jnp.zeros(2)
    f = lambda x: com_rhs(x, zero_u, veh_com, h)
    g = jax.jacfwd(lambda u: com_rhs(xc, u, veh_com, h))(zero_u)  # (6, 2) input vector fields

    def second(x):
        _, (x2,) = jet.jet(f, (x,), ((f(x),),))
        return x2

    x1 = f(xc)
    _, (x2,) = jet.jet(f, (xc,), ((x1,),))
    _, (_, x3) = jet.jet(f, (xc,), ((x1, x2),))
    dx2_g = jax.vmap(lambda gj: jax.jvp(second, (xc,), (gj,))[1], in_axes=1, out_axes=1)(g)
    c = jnp.array([[1.0, 0, 0, 0, 0, 0], [0, -1.0, 1.0, 0, 0, 0]])
    Lf = jnp.stack([c @ xc, c @ x1, c @ x2, c @ x3], axis=1)
    return Lf, c @ dx2_g


def _solve2(A, b):
    """``A^-1 b`` for a 2 x 2 ``A`` by Cramer's rule (no LAPACK call in the vector field; as
    singular as ``A`` is, the result is non-finite, as LU's would be)."""
    det = A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]
    return jnp.stack([A[1, 1] * b[0] - A[0, 1] * b[1], A[0, 0] * b[1] - A[1, 0] * b[0]]) / det


class FeedbackLinearization(Controller):
    """Parker et al.'s controller. Build it with :meth:`parker2007`. ``K_V``, ``K_gamma`` are the
    outer-loop gains on ``(e, e', e'', int e)`` (4 entries; a zero last entry means no integral
    action — the controller then has the same structure and compiled code) and ``omega_ref`` the
    reference-model pole (rad/s), all arrays, so they can be vmapped or differentiated."""

    design: Vehicle
    K_V: jax.Array
    K_gamma: jax.Array
    omega_ref: jax.Array

    @classmethod
    def parker2007(
        cls,
        veh: Vehicle,
        *,
        integral: bool = True,
        omega_ref: float = 1.0,
        Q_V=(10.0, 1.0, 1.0, 1.0),
        R_V=1.0,
        Q_gamma=(1.0, 1.0, 1.0, 1.0),
        R_gamma=0.1,
    ):
        """Parker et al.'s design on the nominal vehicle ``veh`` (its k_ec gangs the canard). Without
        integral action the LQR is designed on (e, e', e'') with the first three weights."""
        return cls.from_weights(
            veh, Q_V, R_V, Q_gamma, R_gamma, integral=integral, omega_ref=omega_ref
        )

    @classmethod
    def from_weights(
        cls, veh: Vehicle, Q_V, R_V, Q_gamma, R_gamma, *, integral=True, omega_ref=1.0
    ):
        """Same, with LQR weights as arrays (differentiable through the Riccati solver)."""
        k = 4 if integral else 3
        pad = lambda K: K if integral else jnp.concatenate([K, jnp.zeros(1)])
        return cls(
            design=com_vehicle(veh),
            K_V=pad(chain_lqr(jnp.asarray(Q_V)[:k], R_V, integral)),
            K_gamma=pad(chain_lqr(jnp.asarray(Q_gamma)[:k], R_gamma, integral)),
            omega_ref=jnp.asarray(omega_ref, dtype=float),
        )

    @property
    def measures(self):
        return ("h", "V", "alpha", "theta", "Q", "Phi", "Phi_dot")

    def init(self, tp, ref0):
        z = jnp.zeros_like(tp.x.V)
        return FLState(
            ref_V=ReferenceModel.at_rest(tp.x.V),
            ref_gamma=ReferenceModel.at_rest(tp.x.gamma),
            int_V=z,
            int_gamma=z,
        )

    def state_scale(self, xc):
        return FLState(
            ref_V=jnp.array([100.0, 1.0, 1.0]),
            ref_gamma=jnp.array([0.01, 0.01, 0.01]),
            int_V=jnp.asarray(10.0),
            int_gamma=jnp.asarray(0.01),
        )

    def step(self, t, y, xc: FLState, r):
        model = ReferenceModel(self.omega_ref)
        dV = model.derivative(xc.ref_V, r.V)
        dg = model.derivative(xc.ref_gamma, r.gamma)
        xcom = jnp.stack([y.V, y.alpha, y.theta, y.Q, y.Phi, y.Phi_dot])
        Lf, Adec = lie_derivatives(self.design, xcom, y.h)
        eV = jnp.concatenate([Lf[0, :3] - xc.ref_V, xc.int_V[None]])
        eg = jnp.concatenate([Lf[1, :3] - xc.ref_gamma, xc.int_gamma[None]])
        u_V = dV[2] - jnp.dot(self.K_V, eV)
        u_g = dg[2] - jnp.dot(self.K_gamma, eg)
        cmd = _solve2(Adec, jnp.stack([u_V - Lf[0, 3], u_g - Lf[1, 3]]))
        xc_dot = FLState(
            ref_V=dV,
            ref_gamma=dg,
            int_V=y.V - xc.ref_V[0],
            int_gamma=(y.theta - y.alpha) - xc.ref_gamma[0],
        )
        return Inputs(Phi=cmd[0], delta_e=cmd[1]), xc_dot
