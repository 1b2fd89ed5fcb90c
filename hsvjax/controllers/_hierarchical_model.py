"""The control design model (CDM) of the hierarchical controllers (the robustness thesis on
hierarchical control, docs/references.md): Mach form, grouped coefficients c0…c11, and the
driver-function fits of the original law.

Design model (the thesis' eqs. 3.9–3.14, Mach form; grouped coefficients of its Appendix A, Table A.1)::

    M'     = c0 + c1 Phi cos(alpha) + c2 de + c3 de^2 - (c4 + c11) sin(gamma)          (3.9)
    alpha' = -c5 - (c1/M) Phi sin(alpha) + c6 de + Q + (c4/M) cos(gamma) - c7 M cos(gamma)  (3.10-11)
    Q'     = c8 + c9 Phi + c10 de                                                   (3.12)
    h'     = M v_s sin(gamma),   theta' = Q                                          (3.13-14)
    gamma' = Q - alpha'

with ``q* = qbar S / (m v_s)`` and the Table A.1 groupings evaluated at the effective angle of
attack of the curve fits ``a = alpha + sum(nu_i eta_i)`` (our CFM's aeroelastic coupling, which
is how the flexible states enter the fits; the thesis writes the same dependence as linear
``C^eta_i eta_i`` terms)::

    l0 = C_L^0 + C_L^a a,            l1 = C_L^de + k_ec C_L^dc
    d0 = C_D^0 + C_D^a a + C_D^a2 a^2, d1 = C_D^de, d2 = C_D^de2 + k_ec^2 C_D^dc2
    m0 = C_M^0 + C_M^a a + C_M^a2 a^2, m1 = C_M^de + k_ec C_M^dc
    t0 = (b2 a^3 + b4 a^2 + b6 a + b8) / (qbar_ref S),  t1 = (b1 a^3 + b3 a^2 + b5 a + b7) / (qbar_ref S)

    c0 = q* (t0 cos(alpha) - d0)       c1 = q* t1          c2 = -q* d1      c3 = -q* d2
    c4 = g / v_s                       c5 = (q*/M)(t0 sin(alpha) + l0)     c6 = -(q*/M) l1
    c7 = v_s / r = 0 (our plant is flat-Earth: no curvature term)
    c8 = [qbar S (zT t0 + cbar m0) + psi . (-2 zeta omega eta' - omega^2 eta + N_0(alpha))] / I_e
    c9 = [qbar S zT t1 + psi . N_Phi s] / I_e,   c10 = [qbar S cbar m1 + psi . (N_de + k_ec N_dc) s] / I_e
    I_e = Iyy + psi . psi,  s = qbar/qbar_ref (or 1)

Reconstructions and deviations from the printed thesis (PDF text is partly garbled):

* **Signs of c2, c3, c6.** Table A.1 prints ``c2 = q* d1``, ``c3 = q* d2``, ``c6 = (q*/M) l1``
  (all positive) but eqs. 3.9–3.10 add ``+c2 de + c3 de^2`` to M' and ``+c6 de`` to alpha';
  drag *decreases* M' and elevator lift *decreases* alpha'. We keep the printed structure of
  3.9–3.10 (and therefore of the control laws 3.53–3.57) and put the sign into the
  coefficients: ``c2 = -q* d1``, ``c3 = -q* d2``, ``c6 = -(q*/M) l1``. Eq. 3.24 prints
  ``t0 sin(alpha) - l0``; we use ``+ l0`` as in the corrected A.6 (the note under Table A.1).
* **Speed of sound.** The thesis holds ``v_s`` constant (3.9 has only ``c4 sin(gamma) = (g/v_s)
  sin(gamma)``, i.e. M' = V'/v_s). Our Mach number uses the 1976 atmosphere, so
  ``M' = V'/a - M^2 a'(h) sin(gamma)``; the extra term is ``c11 = M^2 da/dh`` (about twice c4 at
  100,000 ft, where the temperature rises with altitude). Set ``sound_speed_term=False`` on the
  controller to reproduce the thesis's constant-v_s model.
* **Pitch equation.** The thesis's vehicle has no inertial coupling of the modes into pitch; our
  CFM has ``Iyy Q' = M + psi . eta''``. With the mode accelerations eliminated this is exactly
  ``Q' = (M + psi . F) / (Iyy + psi . psi)`` (Sherman–Morrison), still affine in Phi and de, so it
  is folded into c8–c10 (it vanishes for ``three_mode``, psi = 0).
* Everything is evaluated at the measured ``h`` and ``eta, eta'`` (frozen flexible states), so the
  design model reproduces the plant's rigid-body derivatives to rounding.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp

from .. import _linalg, atmosphere
from .._vehicle import Vehicle

__all__ = [
    "ENVELOPE",
    "CDMState",
    "CDMCoefficients",
    "curve_fit_groups",
    "coefficients",
    "cdm_rates",
    "design_model",
    "cdm_state",
    "DriverFits",
    "fit_driver_functions",
]

# The thesis' Table 4.1 (conditions of the gain-selection / fit envelope).
ENVELOPE = dict(
    mach=(9.0, 11.0),
    alpha=(0.0, math.radians(10.0)),
    gamma=(math.radians(-3.0), math.radians(3.0)),
    Q=(0.0, math.radians(10.0)),
)


class CDMState(eqx.Module):
    """State of the design model: Mach, flight-path angle, angle of attack, pitch rate (rad, rad/s),
    altitude (ft), pitch angle, and the (frozen) flexible states."""

    M: jax.Array
    gamma: jax.Array
    alpha: jax.Array
    Q: jax.Array
    h: jax.Array
    theta: jax.Array
    eta: jax.Array
    eta_dot: jax.Array


class CDMCoefficients(eqx.Module):
    """The grouped coefficient functions c0..c11 (see the module docstring) and q* = qbar S/(m v_s)."""

    c0: jax.Array
    c1: jax.Array
    c2: jax.Array
    c3: jax.Array
    c4: jax.Array
    c5: jax.Array
    c6: jax.Array
    c7: jax.Array
    c8: jax.Array
    c9: jax.Array
    c10: jax.Array
    c11: jax.Array
    qstar: jax.Array


def curve_fit_groups(veh: Vehicle, alpha, eta):
    """Table A.1 groupings ``dict(l0, l1, d0, d1, d2, m0, m1, t0, t1)`` at rigid ``alpha`` and
    flexible states ``eta`` (coefficients per q̄S; thrust coefficients referred to q̄_ref)."""
    a = alpha + jnp.sum(veh.nu * eta, axis=-1)
    b = veh.beta
    qs = veh.qbar_ref * veh.S
    return dict(
        l0=veh.CL_0 + veh.CL_alpha * a,
        l1=veh.CL_de + veh.k_ec * veh.CL_dc,
        d0=veh.CD_0 + veh.CD_alpha * a + veh.CD_alpha2 * a**2,
        d1=veh.CD_de,
        d2=veh.CD_de2 + veh.k_ec**2 * veh.CD_dc2,
        m0=veh.CM_0 + veh.CM_alpha * a + veh.CM_alpha2 * a**2,
        m1=veh.CM_de + veh.k_ec * veh.CM_dc,
        t0=(b[..., 1] * a**3 + b[..., 3] * a**2 + b[..., 5] * a + b[..., 7]) / qs,
        t1=(b[..., 0] * a**3 + b[..., 2] * a**2 + b[..., 4] * a + b[..., 6]) / qs,
    )


def coefficients(
    veh: Vehicle, M, alpha, h, eta, eta_dot, *, sound_speed_term: bool = True
) -> CDMCoefficients:
    """The grouped coefficient functions c0..c11 at Mach ``M``, rigid ``alpha``, altitude ``h`` and
    flexible states ``eta, eta_dot`` (see the module docstring for the formulas and sign choices)."""
    vs = atmosphere.speed_of_sound(h)
    V = M * vs
    qbar = atmosphere.dynamic_pressure(h, V, veh.rho0, veh.h0, veh.hs)
    gr = curve_fit_groups(veh, alpha, eta)
    qstar = qbar * veh.S / (veh.m * vs)
    dadh = jax.jvp(atmosphere.speed_of_sound, (h,), (jnp.ones_like(h),))[1]
    s = qbar / veh.qbar_ref if veh.mode_forces_scale_with_qbar else jnp.ones_like(qbar)
    psi = veh.psi
    Ie = veh.Iyy + jnp.sum(psi * psi, axis=-1)
    F0 = (
        -2.0 * veh.zeta * veh.omega * eta_dot
        - veh.omega**2 * eta
        + (veh.N_alpha2 * alpha**2 + veh.N_alpha * alpha + veh.N_0) * s
    )
    qS = qbar * veh.S
    return CDMCoefficients(
        c0=qstar * (gr["t0"] * jnp.cos(alpha) - gr["d0"]),
        c1=qstar * gr["t1"],
        c2=-qstar * gr["d1"],
        c3=-qstar * gr["d2"],
        c4=veh.g / vs,
        c5=qstar / M * (gr["t0"] * jnp.sin(alpha) + gr["l0"]),
        c6=-qstar / M * gr["l1"],
        c7=jnp.zeros_like(M),
        c8=(qS * (veh.zT * gr["t0"] + veh.cbar * gr["m0"]) + jnp.sum(psi * F0, axis=-1)) / Ie,
        c9=(qS * veh.zT * gr["t1"] + jnp.sum(psi * veh.N_Phi, axis=-1) * s) / Ie,
        c10=(
            qS * veh.cbar * gr["m1"] + jnp.sum(psi * (veh.N_de + veh.k_ec * veh.N_dc), axis=-1) * s
        )
        / Ie,
        c11=(M**2 * dadh) if sound_speed_term else jnp.zeros_like(M),
        qstar=qstar,
    )


def cdm_rates(c: CDMCoefficients, s: CDMState, Phi, delta_e):
    """``(M', gamma', alpha', Q')`` of the design model (eqs. 3.9–3.12) from coefficients ``c``."""
    M, g, a = s.M, s.gamma, s.alpha
    M_dot = (
        c.c0
        + c.c1 * Phi * jnp.cos(a)
        + c.c2 * delta_e
        + c.c3 * delta_e**2
        - (c.c4 + c.c11) * jnp.sin(g)
    )
    alpha_dot = (
        -c.c5
        - c.c1 / M * Phi * jnp.sin(a)
        + c.c6 * delta_e
        + s.Q
        + c.c4 / M * jnp.cos(g)
        - c.c7 * M * jnp.cos(g)
    )
    Q_dot = c.c8 + c.c9 * Phi + c.c10 * delta_e
    return M_dot, s.Q - alpha_dot, alpha_dot, Q_dot


def design_model(
    veh: Vehicle, s: CDMState, Phi, delta_e, *, sound_speed_term: bool = True
) -> CDMState:
    """Time derivative of the design-model state (flexible states frozen: their rates are zero)."""
    c = coefficients(veh, s.M, s.alpha, s.h, s.eta, s.eta_dot, sound_speed_term=sound_speed_term)
    M_dot, gamma_dot, alpha_dot, Q_dot = cdm_rates(c, s, Phi, delta_e)
    vs = atmosphere.speed_of_sound(s.h)
    return CDMState(
        M=M_dot,
        gamma=gamma_dot,
        alpha=alpha_dot,
        Q=Q_dot,
        h=s.M * vs * jnp.sin(s.gamma),
        theta=s.Q,
        eta=jnp.zeros_like(s.eta),
        eta_dot=jnp.zeros_like(s.eta_dot),
    )


def cdm_state(y, eta=None, eta_dot=None) -> CDMState:
    """Design-model state from a plant :class:`hsvjax.State` (or measurement)."""
    eta = y.eta if eta is None else eta
    eta_dot = y.eta_dot if eta_dot is None else eta_dot
    if eta_dot is None:
        eta_dot = jnp.zeros_like(eta)
    return CDMState(
        M=atmosphere.mach(y.h, y.V),
        gamma=y.theta - y.alpha,
        alpha=y.alpha,
        Q=y.Q,
        h=y.h,
        theta=y.theta,
        eta=eta,
        eta_dot=eta_dot,
    )


class DriverFits(eqx.Module):
    """Least-squares driver-function fits of the original controller (eqs. 3.22–3.24)::

        t0 cos(alpha) - d0 ≈ s0 + s1 eta1 + s2 alpha^2
        t1                 ≈ p0 + p1 alpha
        t0 sin(alpha) + l0 ≈ r0 + r1 eta1 + r2 alpha

    ``s, p, r`` the coefficients, ``rms`` and ``max_abs`` the fit residuals (per fit, in the
    units of the driver functions, i.e. per q̄S) and ``rel_rms`` the RMS residual relative to the
    RMS of the fitted function."""

    s: jax.Array
    p: jax.Array
    r: jax.Array
    rms: jax.Array
    max_abs: jax.Array
    rel_rms: jax.Array


def fit_driver_functions(veh: Vehicle, n: int = 21) -> DriverFits:
    """Fit eqs. 3.22–3.24 by least squares over the thesis' envelope (Table 4.1).

    The driver functions depend on alpha and the flexible states only (q̄ is factored out). The
    thesis gives no eta range; we sample alpha in [0, 10] deg, Phi in [0.1, 1.1] and the elevator
    in [-20, 20] deg on an ``n x 5 x 5`` grid at M ∈ {9, 10, 11} and q̄ = 1500 psf, with eta at
    its quasi-static value eta = N / omega^2 (the equilibrium of the mode equations), so eta1
    spans the values it takes in flight; eta2, eta3 are absorbed by the fit (the residual)."""
    al = jnp.linspace(*ENVELOPE["alpha"], n)
    ph = jnp.linspace(0.1, 1.1, 5)
    de = jnp.linspace(math.radians(-20.0), math.radians(20.0), 5)
    A, P, D = jnp.meshgrid(al, ph, de, indexing="ij")
    A, P, D = A.ravel(), P.ravel(), D.ravel()
    s = (1500.0 / veh.qbar_ref) if veh.mode_forces_scale_with_qbar else 1.0
    N = (
        veh.N_alpha2 * A[:, None] ** 2
        + veh.N_alpha * A[:, None]
        + veh.N_0
        + (veh.N_de + veh.k_ec * veh.N_dc) * D[:, None]
        + veh.N_Phi * P[:, None]
    ) * s
    eta = N / veh.omega**2
    gr = jax.vmap(lambda a, e: curve_fit_groups(veh, a, e))(A, eta)
    f1 = gr["t0"] * jnp.cos(A) - gr["d0"]
    f2 = gr["t1"]
    f3 = gr["t0"] * jnp.sin(A) + gr["l0"]
    one = jnp.ones_like(A)
    X1 = jnp.stack([one, eta[:, 0], A**2], axis=1)
    X2 = jnp.stack([one, A], axis=1)
    X3 = jnp.stack([one, eta[:, 0], A], axis=1)
    out = []
    for X, f in ((X1, f1), (X2, f2), (X3, f3)):
        coef = _linalg.lstsq(X, f)
        res = X @ coef - f
        out.append(
            (
                coef,
                jnp.sqrt(jnp.mean(res**2)),
                jnp.max(jnp.abs(res)),
                jnp.sqrt(jnp.mean(res**2)) / jnp.sqrt(jnp.mean(f**2)),
            )
        )
    return DriverFits(
        s=out[0][0],
        p=out[1][0],
        r=out[2][0],
        rms=jnp.stack([o[1] for o in out]),
        max_abs=jnp.stack([o[2] for o in out]),
        rel_rms=jnp.stack([o[3] for o in out]),
    )
