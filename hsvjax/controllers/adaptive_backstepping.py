"""Robust adaptive backstepping with input saturation (Sun et al.; docs/references.md).

The design model is split into a velocity subsystem (fuel equivalence ratio) and a strict-feedback
altitude subsystem h → γ → α → q → δe (:mod:`hsvjax.controllers._backstepping_model`). Each step
has a virtual control, an adaptive bound on its uncertainty with a continuous robust term
``λ̂ c z / (|z| + ε)``, and the derivatives of the virtual controls come from first-order filters
instead of analytic differentiation (the "explosion of terms"). Auxiliary systems σ_Φ, σ_δe carry
the part of the error the saturated inputs could not remove.

Velocity loop (paper eqs. 17–21, 73)::

    z_V = V - V_d
    Phi  = g_V^-1 (-k_V (z_V - σ_Φ) - f_V + V_d' - λ̂_V c_V z_V / (|z_V| + ε_V))          (20)
    λ̂_V' = a_V c_V z_V^2 / (|z_V| + ε_V)  if |z_V| > ε_V / (c_V - 1), else 0              (73)

Altitude loop (eqs. 28–61)::

    z_h = h - h_d,   γ_d = (-k_h z_h + h_d') / V                                          (31)
    z_γ = γ - γ̄,    α_d = g_γ^-1 (-k_γ z_γ - f_γ + γ̄' - ρ_γ - (V / V_n^2) z_h)            (41)
    z_α = α - ᾱ,    q_d = -k_α z_α - f_α + ᾱ' - ρ_α - g_γ z_γ                             (50)
    z_q = q - q̄,    δe  = g_q^-1 (-k_q (z_q - σ_δe) + q̄' - f_q - ρ_q - z_α)               (60)
    ρ_i = λ̂_i c_i z_i / (|z_i| + ε_i),   λ̂_i' = a_i c_i z_i^2 / (|z_i| + ε_i) - a_i λ̂_i  (42, 51, 61)

where γ̄, ᾱ, q̄ are the filter states that follow the virtual controls γ_d, α_d, q_d: with the
filter error ``e = x̄ - x_d``, the paper's hyperbolic-tangent filter (eqs. 34, 47, 56) is
``x̄' = -e / τ - l tanh(ξ l e)`` (:class:`TanhFilter`) and the classical dynamic-surface filter
is ``x̄' = -e / τ`` (:class:`LinearFilter`, the paper's comparison). On the design model (no
uncertainty) the closed-loop errors obey exactly::

    z_h' = -k_h z_h + V z_γ + V e_γ
    z_γ' = -k_γ z_γ - (V / V_n^2) z_h - ρ_γ + g_γ z_α + g_γ e_α
    z_α' = -k_α z_α - g_γ z_γ - ρ_α + z_q + e_q
    z_q' = -k_q (z_q - σ_δe) - ρ_q - z_α + g_q Δδe
    z_V' = -k_V (z_V - σ_Φ) - ρ_V + g_V ΔΦ,    Δu = sat(u) - u

(the filter-error terms ``V e_γ``, ``g_γ e_α``, ``e_q`` are the usual dynamic-surface residuals that
the paper's eqs. 46, 55 leave out).

Reconstructions (the published text is partly garbled; each choice is derived from the Lyapunov
analysis around it, see also the notebook ``notebooks/adaptive_backstepping.ipynb``):

* **Altitude step and k_h.** The paper's eq. 30 reads ``z_h' = z_h V γ_d + z_h V z_γ - h_d'``; from
  ``h' = V γ`` (eq. 29) and eq. 31 it must be ``z_h' = -k_h z_h + V z_γ``. Its ``Y_h = z_h^2 / 2``
  adds ft² to the rad² of ``Y_γ``, and the cross term it cancels puts ``-V z_h`` into α_d (eq. 41):
  taken literally that is ``V / g_γ`` ≈ 5·10⁴ rad of angle of attack per foot of altitude error.
  We weight the altitude error by a normalising speed: ``Y_h = z_h^2 / (2 V_n^2)``, which turns the
  cross term into ``-(V / V_n^2) z_h`` (the gain ``V_n``, default the altitude-profile trim speed 7846.4 ft/s).
  The (z_h, z_γ) pair then has the characteristic polynomial
  ``s^2 + (k_γ + k_h) s + k_γ k_h + V^2 / V_n^2``: with the paper's k_γ = 2 it is a double pole
  near -1 rad/s, *whatever* k_h is, because the altitude error is fed back through the cross term.
  We therefore keep the printed **k_h = 0.0001**: read alone, eq. 31 would give a 10⁴ s altitude
  time constant, but in the reconstructed loop k_h only adds ``k_h`` to the damping and
  ``k_γ k_h`` to the stiffness (both negligible); it sets the ``-k_h z_h^2`` margin of the Lyapunov
  derivative, which is what the paper's ε = min{k_h, ...} uses. A user who drops the cross term
  (``V_n → ∞``) must raise k_h to ~0.5 1/s instead.
* **Auxiliary systems (eqs. 19, 59).** As printed, ``σ' = -k_σ σ - (|z g Δ| + Δ²/2)/σ - Δ`` for
  |σ| ≥ ψ and ``σ' = 0`` inside the band |σ| < ψ. Started from σ = 0 (inside the band) σ never
  moves, and outside the band the ``1/σ`` term is not Lipschitz (its slope near |σ| = ψ = 0.001 is
  ~10⁸ 1/s during saturation, beyond any explicit integrator). Its role in the proof is only to
  cancel the cross terms of Young's inequality. The printed ``-Δ`` also has the sign that *adds*
  to the saturated error for the fuel loop (g_V > 0). We use the standard linear auxiliary system
  ``σ' = -k_σ σ + g Δ`` (:class:`LinearAuxiliary`): then on the design model
  ``(z - σ)' = -k (z - σ) - ρ + k_σ σ``, free of the saturation excess ``g Δ``, i.e. σ absorbs
  exactly what the saturation took away, and decays at k_σ once the input is back inside its
  limits. ψ_Φ, ψ_δe are therefore not used. :class:`NoAuxiliary` switches the auxiliary systems off.
* **Filters (eqs. 34, 47, 56).** The printed ``e_f = γ_d - γ_d`` is the filter state minus the
  virtual control; the bound (45) uses ``|x| - x tanh(x/ε) ≤ 0.2785 ε`` (the printed 0.2758 is the
  root of k = e^-(k+1), 0.2785). With the printed l = 0.1, ξ = 0.5 the tanh term adds
  ``ξ l^2 = 0.005`` 1/s to the filter's 1/τ = 20 1/s for errors below ~1/(ξ l) = 20: the two filters
  differ by ~0.03 % on this manoeuvre.
* **Adaptive law of λ_V.** Eq. 21 without leakage, with the dead zone of eq. 73 (λ̂_V frozen inside
  |z_V| ≤ ε_V / (c_V - 1) = 50 ft/s with the paper's gains). The other laws have the printed
  leakage ``-a λ̂``.
* **Design model.** ``f_q`` includes the C_M^α² term of this library's fits; the thrust terms of
  f_γ and f_q use the applied (saturated) fuel ratio. The flexible states, the elevator lift and
  the surface drag are perturbations (Sun et al.: the controller uses rigid-body feedback only).

The paper's sufficient conditions k_σΦ > (k_V + 1)/2 and k_σδe > (k_q + 1)/2 are *not* met by its
own gains (1.2 against 1.5 and 3); the closed loop does not need them (they come from Young's
inequality).
"""

from __future__ import annotations

import warnings

import equinox as eqx
import jax
import jax.numpy as jnp

from .._dynamics import Inputs, State
from .._vehicle import Vehicle
from ..references import Prefilter
from ._backstepping_model import StrictFeedbackTerms, strict_feedback_terms
from ._backstepping_parts import (  # noqa: F401  (re-exported)
    ALTITUDE_PROFILE_SPEED,
    GAIN_BOUNDS,
    GAIN_NAMES,
    GAIN_RANGES,
    SUN_GAINS,
    AdaptiveBacksteppingGains,
    AuxiliarySystem,
    BacksteppingState,
    BacksteppingTerms,
    DerivativeFilter,
    LinearAuxiliary,
    LinearFilter,
    NoAuxiliary,
    TanhFilter,
    _robust,
)
from .base import Controller


def __getattr__(name):
    # deprecated spellings, kept for one release
    if name == "SEED_GAINS":
        warnings.warn(
            "hsvjax.controllers.adaptive_backstepping.SEED_GAINS is deprecated: use SUN_GAINS.",
            DeprecationWarning,
            stacklevel=2,
        )
        return SUN_GAINS
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


class AdaptiveBackstepping(Controller):
    """Sun et al.'s robust adaptive backstepping controller with input saturation (see the module
    docstring for the law and the reconstructions).

    Fields: ``design`` — the nominal vehicle the design model uses (its ``k_ec`` gangs the canard and
    its ``Phi_min/Phi_max/de_min/de_max`` are the limits the controller knows; pass the scenario's
    plant, e.g. ``hj.scenarios.altitude_profile_vehicle()``); ``gains``
    (:class:`AdaptiveBacksteppingGains`); ``prefilter`` — the second-order command prefilter of
    altitude and speed; ``filter`` — a :class:`DerivativeFilter` (:class:`TanhFilter`, the paper's,
    or :class:`LinearFilter`); ``auxiliary`` — an :class:`AuxiliarySystem`
    (:class:`LinearAuxiliary` or :class:`NoAuxiliary`).

    Feedback: rigid-body states only (h, V, α, θ, Q). Commands: the unsaturated Φ and δe (the
    plant saturates them; the controller computes the same saturation for Δ).
    """

    design: Vehicle
    gains: AdaptiveBacksteppingGains
    prefilter: Prefilter
    filter: DerivativeFilter
    auxiliary: AuxiliarySystem

    @classmethod
    def sun(
        cls,
        veh: Vehicle,
        gains: AdaptiveBacksteppingGains | None = None,
        *,
        filter: DerivativeFilter | None = None,
        auxiliary: AuxiliarySystem | None = None,
        prefilter: Prefilter | None = None,
    ):
        """Sun et al.'s design on the nominal vehicle ``veh`` (gains default to theirs; prefilter
        ω_f = 0.03 rad/s, ζ_f = 0.95; tanh filters; linear auxiliary systems)."""
        if not isinstance(veh, Vehicle):
            raise TypeError(
                "AdaptiveBackstepping.sun(veh): veh must be an hsvjax.Vehicle (the nominal design vehicle)."
            )
        return cls(
            design=veh,
            gains=AdaptiveBacksteppingGains.sun() if gains is None else gains,
            prefilter=Prefilter(jnp.asarray(0.03), jnp.asarray(0.95))
            if prefilter is None
            else prefilter,
            filter=TanhFilter() if filter is None else filter,
            auxiliary=LinearAuxiliary() if auxiliary is None else auxiliary,
        )

    def __check_init__(self):
        if not isinstance(self.filter, DerivativeFilter):
            raise TypeError(
                "AdaptiveBackstepping: filter must be a DerivativeFilter (TanhFilter() or LinearFilter())."
            )
        if not isinstance(self.auxiliary, AuxiliarySystem):
            raise TypeError(
                "AdaptiveBackstepping: auxiliary must be an AuxiliarySystem "
                "(LinearAuxiliary() or NoAuxiliary())."
            )

    @property
    def measures(self):
        return ("h", "V", "alpha", "theta", "Q")

    def state_scale(self, xc):
        return BacksteppingState(
            h_ref=jnp.array([1000.0, 10.0]),
            V_ref=jnp.array([100.0, 1.0]),
            sigma_Phi=jnp.asarray(1.0),
            lam_V=jnp.asarray(1.0),
            gamma_f=jnp.asarray(0.01),
            alpha_f=jnp.asarray(0.01),
            q_f=jnp.asarray(0.01),
            lam_gamma=jnp.asarray(0.01),
            lam_alpha=jnp.asarray(0.01),
            lam_q=jnp.asarray(0.01),
            sigma_de=jnp.asarray(0.01),
        )

    def init(self, tp, ref0):
        """Prefilters at rest at the first reference, σ = λ̂ = 0, and every filter state on its
        virtual control (zero filter errors at t = 0)."""
        x = tp.x
        z = jnp.zeros_like(x.V)
        xc = BacksteppingState(
            h_ref=Prefilter.at_rest(ref0.h),
            V_ref=Prefilter.at_rest(ref0.V),
            sigma_Phi=z,
            lam_V=z,
            gamma_f=z,
            alpha_f=z,
            q_f=z,
            lam_gamma=z,
            lam_alpha=z,
            lam_q=z,
            sigma_de=z,
        )
        y = State(x.h, x.V, x.alpha, x.theta, x.Q, x.eta, x.eta_dot)
        for name in (
            "gamma",
            "alpha",
            "q",
        ):  # each virtual control needs only the filters before it
            tm = self.terms(y, xc)
            xc = eqx.tree_at(lambda s, n=name: getattr(s, f"{n}_f"), xc, getattr(tm, f"{name}_d"))
        return xc

    def terms(self, y: State, xc: BacksteppingState) -> BacksteppingTerms:
        """Evaluate the law at measurement ``y`` (h, V, α, θ, Q) and controller state ``xc``."""
        K, veh, flt = self.gains, self.design, self.filter
        h, V, alpha, q = y.h, y.V, y.alpha, y.Q
        gamma = y.theta - y.alpha
        h_d, hdot_d = xc.h_ref[..., 0], xc.h_ref[..., 1]
        V_d, Vdot_d = xc.V_ref[..., 0], xc.V_ref[..., 1]
        # velocity subsystem (f_V, g_V do not depend on Phi)
        m0 = strict_feedback_terms(veh, h, V, alpha, gamma, jnp.zeros_like(V))
        z_V = V - V_d
        rho_V = _robust(xc.lam_V, K.c_V, z_V, K.eps_V)
        Phi = (-K.k_V * (z_V - xc.sigma_Phi) - m0.f_V + Vdot_d - rho_V) / m0.g_V  # (20)
        Phi_sat = jnp.clip(Phi, veh.Phi_min, veh.Phi_max)
        # altitude subsystem, at the applied fuel ratio
        m = strict_feedback_terms(veh, h, V, alpha, gamma, Phi_sat)
        z_h = h - h_d
        gamma_d = (-K.k_h * z_h + hdot_d) / V  # (31)
        e_gamma = xc.gamma_f - gamma_d
        gamma_f_dot = flt.rate(e_gamma, K.tau_gamma, K.l_gamma, K.xi_gamma)  # (34)
        z_gamma = gamma - xc.gamma_f
        rho_gamma = _robust(xc.lam_gamma, K.c_gamma, z_gamma, K.eps_gamma)
        alpha_d = (
            -K.k_gamma * z_gamma - m.f_gamma + gamma_f_dot - rho_gamma - V / K.V_n**2 * z_h
        ) / m.g_gamma  # (41)
        e_alpha = xc.alpha_f - alpha_d
        alpha_f_dot = flt.rate(e_alpha, K.tau_alpha, K.l_alpha, K.xi_alpha)  # (47)
        z_alpha = alpha - xc.alpha_f
        rho_alpha = _robust(xc.lam_alpha, K.c_alpha, z_alpha, K.eps_alpha)
        q_d = (
            -K.k_alpha * z_alpha - m.f_alpha + alpha_f_dot - rho_alpha - m.g_gamma * z_gamma
        )  # (50)
        e_q = xc.q_f - q_d
        q_f_dot = flt.rate(e_q, K.tau_q, K.l_q, K.xi_q)  # (56)
        z_q = q - xc.q_f
        rho_q = _robust(xc.lam_q, K.c_q, z_q, K.eps_q)
        de = (-K.k_q * (z_q - xc.sigma_de) + q_f_dot - m.f_q - rho_q - z_alpha) / m.g_q  # (60)
        de_sat = jnp.clip(de, veh.de_min, veh.de_max)
        return BacksteppingTerms(
            z_V=z_V,
            z_h=z_h,
            z_gamma=z_gamma,
            z_alpha=z_alpha,
            z_q=z_q,
            gamma_d=gamma_d,
            alpha_d=alpha_d,
            q_d=q_d,
            e_gamma=e_gamma,
            e_alpha=e_alpha,
            e_q=e_q,
            gamma_f_dot=gamma_f_dot,
            alpha_f_dot=alpha_f_dot,
            q_f_dot=q_f_dot,
            rho_V=rho_V,
            rho_gamma=rho_gamma,
            rho_alpha=rho_alpha,
            rho_q=rho_q,
            Phi=Phi,
            Phi_sat=Phi_sat,
            dPhi=Phi_sat - Phi,
            delta_e=de,
            delta_e_sat=de_sat,
            d_delta_e=de_sat - de,
            h_d=h_d,
            hdot_d=hdot_d,
            V_d=V_d,
            Vdot_d=Vdot_d,
            model=StrictFeedbackTerms(
                f_V=m0.f_V,
                g_V=m0.g_V,
                f_gamma=m.f_gamma,
                g_gamma=m.g_gamma,
                f_alpha=m.f_alpha,
                f_q=m.f_q,
                g_q=m.g_q,
                qbar=m.qbar,
            ),
        )

    def state_derivative(
        self, tm: BacksteppingTerms, xc: BacksteppingState, r
    ) -> BacksteppingState:
        """Controller-state derivative from the law's terms and the raw reference ``r``."""
        K, aux = self.gains, self.auxiliary
        zV2 = K.c_V * tm.z_V**2 / (jnp.abs(tm.z_V) + K.eps_V)
        lam_V_dot = jnp.where(jnp.abs(tm.z_V) > K.eps_V / (K.c_V - 1.0), K.a_V * zV2, 0.0)  # (73)
        adapt = lambda a, c, z, eps, lam: (
            a * c * z**2 / (jnp.abs(z) + eps) - a * lam
        )  # (42, 51, 61)
        return BacksteppingState(
            h_ref=self.prefilter.derivative(xc.h_ref, r.h),
            V_ref=self.prefilter.derivative(xc.V_ref, r.V),
            sigma_Phi=aux.rate(xc.sigma_Phi, K.k_sigma_Phi, tm.model.g_V, tm.dPhi),
            lam_V=lam_V_dot,
            gamma_f=tm.gamma_f_dot,
            alpha_f=tm.alpha_f_dot,
            q_f=tm.q_f_dot,
            lam_gamma=adapt(K.a_gamma, K.c_gamma, tm.z_gamma, K.eps_gamma, xc.lam_gamma),
            lam_alpha=adapt(K.a_alpha, K.c_alpha, tm.z_alpha, K.eps_alpha, xc.lam_alpha),
            lam_q=adapt(K.a_q, K.c_q, tm.z_q, K.eps_q, xc.lam_q),
            sigma_de=aux.rate(xc.sigma_de, K.k_sigma_de, tm.model.g_q, tm.d_delta_e),
        )

    def step(self, t, y, xc, r):
        tm = self.terms(y, xc)
        return Inputs(Phi=tm.Phi, delta_e=tm.delta_e), self.state_derivative(tm, xc, r)


def with_gains(ctrl: AdaptiveBackstepping, gains: dict) -> AdaptiveBackstepping:
    """``ctrl`` with the named gains replaced (the ``apply`` of a tuning gain space)::

    space = hj.tuning.GainSpace(ctrl.gains.as_dict(), GAIN_BOUNDS, with_gains)
    """
    new = AdaptiveBacksteppingGains(**{**ctrl.gains.as_dict(), **gains})
    return eqx.tree_at(lambda c: c.gains, ctrl, new)


@eqx.filter_jit
def terms_along(ctrl: AdaptiveBackstepping, sim) -> BacksteppingTerms:
    """The law's terms (:class:`BacksteppingTerms`) at every saved sample of a simulation ``sim``
    of ``ctrl`` (time series: errors, virtual controls, filter errors, saturation excesses)."""
    x = sim.x
    y = State(x.h, x.V, x.alpha, x.theta, x.Q, x.eta, x.eta_dot)
    return jax.vmap(ctrl.terms)(y, sim.xc)
