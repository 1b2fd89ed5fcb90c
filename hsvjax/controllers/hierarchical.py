"""The hierarchical (two-time-scale) controllers of the robustness thesis on hierarchical control
(docs/references.md), on their control design model (:mod:`hsvjax.controllers._hierarchical_model`).

* :class:`NewHierarchical` — the "new" law (§3.3, a modified Fiorentini design): Phi by exact
  inversion of the Mach equation (3.53), alpha_r = alpha* - K2 (gamma - gamma_r) (3.55), Q_r (3.56),
  elevator (3.57);
* :class:`OriginalHierarchical` — the "original" law (McKenna, §3.2 with the step-1 corrections):
  driver-function fits, alpha_r and Phi from the "cubic linearized" solution (3.33–3.34), Q_r
  (3.45), elevator (3.48).

Both share :class:`Hierarchical` (abstract: the design vehicle, the gains K1…K4, the measurement
and the inner pitch-rate loop); build them with ``Hierarchical.new(veh)`` / ``Hierarchical.original(veh)``.
"""

from __future__ import annotations

import abc
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp

from .._dynamics import Inputs
from .._trim import FlightCondition, trim
from .._vehicle import Vehicle
from ._hierarchical_model import (
    ENVELOPE,
    CDMCoefficients,
    CDMState,
    DriverFits,
    cdm_state,
    coefficients,
    design_model,
    fit_driver_functions,
)
from .base import Controller

__all__ = [
    "THESIS_GAINS",
    "HierarchicalGains",
    "HierarchicalTerms",
    "Hierarchical",
    "NewHierarchical",
    "OriginalHierarchical",
    "ENVELOPE",
    "CDMState",
    "CDMCoefficients",
    "DriverFits",
    "cdm_state",
    "coefficients",
    "design_model",
    "fit_driver_functions",
]

THESIS_GAINS = (0.025, 0.46, 3.8, 5.31)
"""The robustness thesis' selected gains K1..K4 (its Table 4.3; docs/references.md)."""


def __getattr__(name):
    # deprecated spellings, kept for one release
    if name == "SEED_GAINS":
        warnings.warn(
            "hsvjax.controllers.hierarchical.SEED_GAINS is deprecated: use THESIS_GAINS.",
            DeprecationWarning,
            stacklevel=2,
        )
        return THESIS_GAINS
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


class HierarchicalGains(eqx.Module):
    """Gains K1 (Mach), K2 (flight-path angle), K3 (angle of attack), K4 (pitch rate), arrays."""

    K1: jax.Array
    K2: jax.Array
    K3: jax.Array
    K4: jax.Array

    def __init__(
        self, K1=THESIS_GAINS[0], K2=THESIS_GAINS[1], K3=THESIS_GAINS[2], K4=THESIS_GAINS[3]
    ):
        self.K1, self.K2, self.K3, self.K4 = (jnp.asarray(k, dtype=float) for k in (K1, K2, K3, K4))

    @classmethod
    def thesis(cls):
        """The thesis' K = (0.025, 0.46, 3.8, 5.31)."""
        return cls(*THESIS_GAINS)


def _quadratic_root(A, B, C):
    """Root of ``A x^2 + B x + C = 0`` that tends to ``-C/B`` as ``A -> 0`` (numerically stable;
    a negative discriminant is clamped to zero)."""
    d = B**2 - 4.0 * A * C
    pos = d > 0
    disc = jnp.where(pos, jnp.sqrt(jnp.where(pos, d, 1.0)), 0.0)  # NaN-free derivatives at d <= 0
    sgn = jnp.where(B >= 0, 1.0, -1.0)
    return -2.0 * C / (B + sgn * disc)


class HierarchicalTerms(eqx.Module):
    """Everything one evaluation of the control law computes (for analysis and tests)."""

    Phi: jax.Array
    delta_e: jax.Array
    alpha_r: jax.Array
    Q_r: jax.Array
    delta_e_psi: jax.Array
    delta_e_zeta: jax.Array
    M: jax.Array
    gamma: jax.Array


class Hierarchical(Controller):
    """Abstract base of the hierarchical laws on the design model of a *nominal* vehicle
    ``design``: the gains K1…K4 (:class:`HierarchicalGains`, arrays: vmappable, differentiable), the
    measurement (rigid and flexible states), and the inner pitch-rate loop they share.

    Build one with :meth:`new` (:class:`NewHierarchical`) or :meth:`original`
    (:class:`OriginalHierarchical`). ``sound_speed_term=False`` reproduces the thesis'
    constant-speed-of-sound design model (docs/model.md).

    Note on the alpha error dynamics: Q_r is computed with ``de_psi``, not the applied elevator,
    so on the design model ``alpha' = -K3 (alpha - alpha_r) + (Q - Q_r) + c6 (de - de_psi)``: the
    target ``alpha' = -K3 (alpha - alpha_r)`` holds on the fast manifold ``Q = Q_r`` (where
    ``de = de_psi``), as the time-scale design intends.
    """

    design: eqx.AbstractVar[Vehicle]
    gains: eqx.AbstractVar[HierarchicalGains]
    # every law also has a static ``sound_speed_term: bool`` field (declared in the final classes,
    # after their own array fields)

    @staticmethod
    def new(
        veh: Vehicle,
        gains: HierarchicalGains | None = None,
        *,
        alpha_star=None,
        target: FlightCondition | None = None,
        sound_speed_term: bool = True,
        loop: str = "exact",
        own_trim: bool = False,
    ) -> NewHierarchical:
        """The thesis' §3.3 law: Phi by exact inversion of the Mach equation (3.53), alpha_r = alpha* -
        K2 (gamma - gamma_r) (3.55), Q_r (3.56), elevator (3.57).

        ``alpha*``: given directly, or the trim alpha of ``target`` (e.g.
        ``FlightCondition(mach=10, qbar=1500, gamma=rad(1))`` for the γ step), or (default) computed in
        :meth:`init` at the initial altitude, the first reference Mach and flight-path angle.

        ``own_trim=True`` takes alpha* from the run's own trim instead of the design vehicle's:
        the plant's start trim angle (which the engine computes for every run, also for a
        perturbed plant) plus the design vehicle's change of trim angle from the start to the
        target condition. On the design vehicle both choices coincide; on a perturbed plant the
        default (``False``) is what a controller built once for the nominal vehicle knows."""
        gains = HierarchicalGains.thesis() if gains is None else gains
        if alpha_star is None and target is not None:
            alpha_star = trim(veh, target).x.alpha
        if alpha_star is not None:
            alpha_star = jnp.asarray(alpha_star, dtype=float)
        if loop not in ("exact", "interim"):
            raise ValueError(f"loop must be 'exact' or 'interim', got {loop!r}.")
        return NewHierarchical(
            design=veh,
            gains=gains,
            alpha_star=alpha_star,
            sound_speed_term=sound_speed_term,
            loop=loop,
            own_trim=own_trim,
        )

    @staticmethod
    def original(
        veh: Vehicle,
        gains: HierarchicalGains | None = None,
        *,
        fits: DriverFits | None = None,
        sound_speed_term: bool = True,
    ) -> OriginalHierarchical:
        """The thesis' §3.2 law (McKenna, with the step-1 corrections): driver-function fits 3.22–3.24
        (least squares over the envelope, :func:`fit_driver_functions`), alpha_r and Phi from the
        "cubic linearized" solution 3.33–3.34, Q_r (3.45), elevator (3.48), interim elevator values
        3.49 (de_zeta, at alpha_r) and 3.50 (de_psi, at alpha)."""
        gains = HierarchicalGains.thesis() if gains is None else gains
        fits = fit_driver_functions(veh) if fits is None else fits
        return OriginalHierarchical(
            design=veh, gains=gains, fits=fits, sound_speed_term=sound_speed_term
        )

    @property
    def measures(self):
        return ("h", "V", "alpha", "theta", "Q", "eta", "eta_dot")

    def state_scale(self, xc):
        return jnp.full(jnp.shape(xc), 0.01)

    @abc.abstractmethod
    def terms(self, s: CDMState, r, alpha_star=None) -> HierarchicalTerms:
        """Evaluate the control law at design-model state ``s`` and reference ``r`` (needs ``r.mach``
        and ``r.gamma``); ``alpha_star`` overrides the new law's target angle of attack."""

    def _coeffs(self, s, alpha):
        return coefficients(
            self.design, s.M, alpha, s.h, s.eta, s.eta_dot, sound_speed_term=self.sound_speed_term
        )

    def _inner(self, c, s, Phi, alpha_r, de_psi):
        """Q_r (3.45/3.56) and the elevator (3.48/3.57) for a given Phi and interim elevator."""
        K = self.gains
        M, g, a = s.M, s.gamma, s.alpha
        Q_r = (
            c.c5
            + c.c1 / M * Phi * jnp.sin(a)
            - c.c6 * de_psi
            - c.c4 / M * jnp.cos(g)
            + c.c7 * M * jnp.cos(g)
            - K.K3 * (a - alpha_r)
        )
        de = (-K.K4 * (s.Q - Q_r) - c.c8 - c.c9 * Phi) / c.c10
        return Q_r, de


class NewHierarchical(Hierarchical):
    """The "new" law (§3.3, modified Fiorentini); see :meth:`Hierarchical.new`. ``alpha_star`` is
    the trim angle of attack of the target condition (``None``: trim the design vehicle at the
    first reference in :meth:`init`); the controller state is the constant alpha* (zero
    derivative).

    Algebraic loop (new law). 3.53 needs the elevator and 3.57 needs Phi; Q_r (3.56) uses the
    interim elevator ``de_psi = -(c8 + c9 Phi)/c10`` (3.50), which needs Phi. Everything except
    3.53 is affine in Phi, so ``de = a0 + a1 Phi``; inserting this into the Mach equation gives a
    quadratic in Phi, solved exactly (the root continuous with the linear solution). Hence with
    ideal actuators the Mach and pitch-rate error dynamics hold exactly. (The thesis does not say
    how it broke the loop; its original law uses the interim value ``de_zeta`` in 3.25 for the
    same purpose, which :meth:`original` follows.) ``loop="interim"`` instead puts the interim
    elevator ``de_psi`` (3.50) into 3.53, in the spirit of 3.25: then M' = -K1 (M - M_r) holds
    only on Q = Q_r. Caveat of the exact loop: the coefficient of Phi in the quadratic,
    ``c1 cos(alpha) + c2 a1 + 2 c3 a0 a1`` (thrust per Phi against the elevator drag that the
    Phi-dependence of the elevator brings), can pass through zero far from trim (e.g. alpha = 5 deg,
    Q = 5-10 deg/s, gamma = 3 deg on three_mode with the thesis' gains): there Phi and the elevator
    blow up. Near the γ step trajectory it is far from zero.
    """

    design: Vehicle
    gains: HierarchicalGains
    alpha_star: jax.Array | None
    sound_speed_term: bool = eqx.field(static=True, default=True)
    loop: str = eqx.field(static=True, default="exact")
    own_trim: bool = eqx.field(static=True, default=False)

    def init(self, tp, ref0):
        if self.alpha_star is not None:
            a_star = self.alpha_star + 0.0 * tp.x.alpha
        else:
            tgt = trim(
                self.design,
                FlightCondition(h=tp.x.h, mach=ref0.mach, gamma=ref0.gamma),
                throw=False,
            )
            a_star = tgt.x.alpha
        if not self.own_trim:
            return a_star
        # the plant's own start trim, shifted by the design vehicle's start-to-target change
        start = trim(
            self.design,
            FlightCondition(h=tp.x.h, V=tp.x.V, gamma=tp.x.theta - tp.x.alpha),
            throw=False,
        )
        return tp.x.alpha + (a_star - start.x.alpha)

    def terms(self, s: CDMState, r, alpha_star=None) -> HierarchicalTerms:
        return self._terms_new(s, r, self.alpha_star if alpha_star is None else alpha_star)

    def _terms_new(self, s, r, alpha_star):
        K = self.gains
        c = self._coeffs(s, s.alpha)
        M, g, a = s.M, s.gamma, s.alpha
        alpha_r = alpha_star - K.K2 * (g - r.gamma)  # 3.55

        def de_of(Phi):
            de_psi = -(c.c8 + c.c9 * Phi) / c.c10  # 3.50
            return de_psi if self.loop == "interim" else self._inner(c, s, Phi, alpha_r, de_psi)[1]

        a0 = de_of(0.0)
        a1 = de_of(1.0) - a0  # de = a0 + a1 Phi
        v = -K.K1 * (M - r.mach) - c.c0 + (c.c4 + c.c11) * jnp.sin(g)  # 3.53 numerator
        # c1 cos(a) Phi + c2 (a0 + a1 Phi) + c3 (a0 + a1 Phi)^2 = v
        Phi = _quadratic_root(
            c.c3 * a1**2,
            c.c1 * jnp.cos(a) + c.c2 * a1 + 2.0 * c.c3 * a0 * a1,
            c.c2 * a0 + c.c3 * a0**2 - v,
        )
        de_psi = -(c.c8 + c.c9 * Phi) / c.c10
        Q_r, de = self._inner(c, s, Phi, alpha_r, de_psi)
        return HierarchicalTerms(
            Phi=Phi,
            delta_e=de,
            alpha_r=alpha_r,
            Q_r=Q_r,
            delta_e_psi=de_psi,
            delta_e_zeta=de_psi,
            M=M,
            gamma=g,
        )

    def step(self, t, y, xc, r):
        tm = self._terms_new(cdm_state(y), r, xc)
        return Inputs(Phi=tm.Phi, delta_e=tm.delta_e), jnp.zeros_like(xc)


class OriginalHierarchical(Hierarchical):
    """The "original" law (McKenna, §3.2); see :meth:`Hierarchical.original`. ``fits`` are its
    driver-function fits (:func:`fit_driver_functions`); the controller has no state."""

    design: Vehicle
    gains: HierarchicalGains
    fits: DriverFits
    sound_speed_term: bool = eqx.field(static=True, default=True)

    def init(self, tp, ref0):
        return jnp.zeros(())

    def terms(self, s: CDMState, r, alpha_star=None) -> HierarchicalTerms:
        return self._terms_original(s, r)

    def _terms_original(self, s, r):
        K, f = self.gains, self.fits
        M, g, a = s.M, s.gamma, s.alpha
        c = self._coeffs(s, a)
        q = c.qstar
        eta1 = s.eta[..., 0]
        s0, s1, s2 = f.s[0], f.s[1], f.s[2]
        p0, p1 = f.p[0], f.p[1]
        r0, r1, r2 = f.r[0], f.r[1], f.r[2]

        def slow(de_zeta):
            z1 = (
                -K.K1 * (M - r.mach)
                - q * (s0 + s1 * eta1)
                - c.c2 * de_zeta
                - c.c3 * de_zeta**2
                + (c.c4 + c.c11) * jnp.sin(g)
            )  # 3.28
            z2 = (
                -K.K2 * (g - r.gamma)
                - q / M * (r0 + r1 * eta1)
                + c.c6 * de_zeta
                + c.c4 / M * jnp.cos(g)
                - c.c7 * M * jnp.cos(g)
            )  # 3.29
            # 3.33 with the 1/M of 3.26 made explicit (4.10 multiplies z2 by M): alpha_r = M z2 / (z1 + q* r2)
            alpha_r = M * z2 / (z1 + q * r2)
            Phi = (z1 - q * s2 * alpha_r**2) / (q * (p0 + p1 * alpha_r))  # 3.34
            return alpha_r, Phi

        # de_zeta (3.49) depends on alpha_r and Phi, which depend on de_zeta: fixed-point iterations
        # from de_zeta = 0 (the elevator enters the slow loop only through drag and lift). Far from
        # trim (large demanded alpha_r, e.g. gamma - gamma_r = -4 deg) the iteration can diverge;
        # the interim value is therefore clipped to ±1 rad (a guard only: far beyond the ±20 deg
        # elevator, so that it does not alter the law where the iteration converges).
        lim = 1.0

        def body(de_zeta, _):
            alpha_r, Phi = slow(de_zeta)
            cr = self._coeffs(s, alpha_r)
            return jnp.clip(-(cr.c8 + cr.c9 * Phi) / cr.c10, -lim, lim), None  # 3.49

        de_zeta, _ = jax.lax.scan(body, jnp.zeros_like(M), None, length=8)
        alpha_r, Phi = slow(de_zeta)
        de_psi = -(c.c8 + c.c9 * Phi) / c.c10  # 3.50
        Q_r, de = self._inner(c, s, Phi, alpha_r, de_psi)  # 3.45, 3.48
        return HierarchicalTerms(
            Phi=Phi,
            delta_e=de,
            alpha_r=alpha_r,
            Q_r=Q_r,
            delta_e_psi=de_psi,
            delta_e_zeta=de_zeta,
            M=M,
            gamma=g,
        )

    def step(self, t, y, xc, r):
        tm = self._terms_original(cdm_state(y), r)
        return Inputs(Phi=tm.Phi, delta_e=tm.delta_e), jnp.zeros_like(xc)
