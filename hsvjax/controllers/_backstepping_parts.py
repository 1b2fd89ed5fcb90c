"""Gains, derivative filters, auxiliary systems, state and terms of Sun et al.'s adaptive backstepping (hsvjax.controllers.AdaptiveBackstepping)."""

from __future__ import annotations

import abc
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._backstepping_model import StrictFeedbackTerms

ALTITUDE_PROFILE_SPEED = 7846.4
"""Trim speed of the altitude-profile scenario (ft/s), the default normalising speed V_n."""

GAIN_NAMES = (
    "k_V",
    "k_h",
    "k_gamma",
    "k_alpha",
    "k_q",
    "k_sigma_Phi",
    "k_sigma_de",
    "eps_V",
    "c_V",
    "c_gamma",
    "c_alpha",
    "c_q",
    "xi_gamma",
    "xi_alpha",
    "xi_q",
    "l_gamma",
    "l_alpha",
    "l_q",
    "eps_gamma",
    "eps_alpha",
    "eps_q",
    "a_V",
    "a_gamma",
    "a_alpha",
    "a_q",
    "tau_gamma",
    "tau_alpha",
    "tau_q",
    "V_n",
)

SUN_GAINS = {
    "k_V": 2.0,
    "k_h": 1e-4,
    "k_gamma": 2.0,
    "k_alpha": 2.0,
    "k_q": 5.0,
    "k_sigma_Phi": 1.2,
    "k_sigma_de": 1.2,
    "eps_V": 0.5,
    "c_V": 1.01,
    "c_gamma": 1.01,
    "c_alpha": 1.01,
    "c_q": 1.01,
    "xi_gamma": 0.5,
    "xi_alpha": 0.5,
    "xi_q": 0.5,
    "l_gamma": 0.1,
    "l_alpha": 0.1,
    "l_q": 0.1,
    "eps_gamma": 1e-4,
    "eps_alpha": 1e-3,
    "eps_q": 1e-3,
    "a_V": 0.05,
    "a_gamma": 0.1,
    "a_alpha": 0.1,
    "a_q": 0.1,
    "tau_gamma": 0.05,
    "tau_alpha": 0.05,
    "tau_q": 0.05,
    "V_n": ALTITUDE_PROFILE_SPEED,
}
"""Sun et al. Section 4 gains (ψ_Φ = ψ_δe = 0.001 are not used, see the module docstring), plus the
normalising speed V_n of the reconstructed altitude step."""

GAIN_BOUNDS = {
    **{k: (0.0, math.inf) for k in GAIN_NAMES},
    "c_V": (1.0, math.inf),
    "c_gamma": (1.0, math.inf),
    "c_alpha": (1.0, math.inf),
    "c_q": (1.0, math.inf),
}
"""Bounds for gain tuning: every gain positive, the robust-term constants c > 1 (the paper's
conditions)."""


GAIN_RANGES = {
    **{k: (v / 4.0, 4.0 * v) for k, v in SUN_GAINS.items()},
    "c_V": (1.001, 2.0),
    "c_gamma": (1.001, 2.0),
    "c_alpha": (1.001, 2.0),
    "c_q": (1.001, 2.0),
}
"""Finite sampling ranges (a quarter to four times the paper's value; 1.001–2 for the c's) for random
gain search (``hj.tuning.random_search(..., ranges=GAIN_RANGES)``)."""


class AdaptiveBacksteppingGains(eqx.Module):
    """All gains and filter constants (arrays; names as in :data:`GAIN_NAMES`, units 1/s for the
    k's, a's; s for the τ's; the ε's in the units of their error: ft/s, rad, rad/s; V_n in ft/s).
    Defaults: Sun et al.'s Section 4 values (:data:`SUN_GAINS`)."""

    k_V: jax.Array
    k_h: jax.Array
    k_gamma: jax.Array
    k_alpha: jax.Array
    k_q: jax.Array
    k_sigma_Phi: jax.Array
    k_sigma_de: jax.Array
    eps_V: jax.Array
    c_V: jax.Array
    c_gamma: jax.Array
    c_alpha: jax.Array
    c_q: jax.Array
    xi_gamma: jax.Array
    xi_alpha: jax.Array
    xi_q: jax.Array
    l_gamma: jax.Array
    l_alpha: jax.Array
    l_q: jax.Array
    eps_gamma: jax.Array
    eps_alpha: jax.Array
    eps_q: jax.Array
    a_V: jax.Array
    a_gamma: jax.Array
    a_alpha: jax.Array
    a_q: jax.Array
    tau_gamma: jax.Array
    tau_alpha: jax.Array
    tau_q: jax.Array
    V_n: jax.Array

    def __init__(self, **gains):
        unknown = sorted(set(gains) - set(GAIN_NAMES))
        if unknown:
            raise ValueError(
                f"AdaptiveBacksteppingGains: unknown gain(s) {unknown}; the gains are {GAIN_NAMES}."
            )
        for k in GAIN_NAMES:
            setattr(self, k, jnp.asarray(gains.get(k, SUN_GAINS[k]), dtype=float))

    def __check_init__(self):
        for k in GAIN_NAMES:
            try:
                v = np.asarray(getattr(self, k))
            except (
                jax.errors.TracerArrayConversionError,
                jax.errors.ConcretizationTypeError,
                TypeError,
            ):
                return  # traced (inside jit/vmap/grad): checked where the concrete gains were built
            lo = GAIN_BOUNDS[k][0]
            if np.any(v <= lo):
                raise ValueError(
                    f"AdaptiveBacksteppingGains: {k} = {v} must be > {lo:g}"
                    + (" (the robust term needs c > 1)." if lo == 1.0 else " (a positive gain).")
                )

    @classmethod
    def sun(cls):
        """Sun et al.'s gains (k_h = 0.0001 as printed; see the module docstring)."""
        return cls()

    def as_dict(self) -> dict:
        """``{name: array}`` (the starting point of a :class:`hsvjax.tuning.GainSpace`)."""
        return {k: getattr(self, k) for k in GAIN_NAMES}


# --------------------------------------------------------------------------- strategies


class DerivativeFilter(eqx.Module):
    """How a filter state x̄ follows its virtual control x_d: ``rate(e, tau, l, xi)`` is x̄' for the
    filter error ``e = x̄ - x_d``. Subclass it (a final class) for another filter."""

    @abc.abstractmethod
    def rate(self, e, tau, l, xi):
        """Filter-state derivative (the estimate of the virtual control's derivative)."""


class TanhFilter(DerivativeFilter):
    """Sun et al.'s first-order filter with a hyperbolic-tangent term (eqs. 34, 47, 56):
    ``x̄' = -e / τ - l tanh(ξ l e)``."""

    def rate(self, e, tau, l, xi):
        return -e / tau - l * jnp.tanh(xi * l * e)


class LinearFilter(DerivativeFilter):
    """The classical dynamic-surface-control filter ``x̄' = -e / τ`` (the paper's comparison; its
    tanh filter with l = 0)."""

    def rate(self, e, tau, l, xi):
        return -e / tau


class AuxiliarySystem(eqx.Module):
    """Anti-windup auxiliary system: ``rate(sigma, k_sigma, g, delta)`` is σ' for the saturation
    excess ``delta = sat(u) - u`` of an input with input gain ``g``."""

    @abc.abstractmethod
    def rate(self, sigma, k_sigma, g, delta):
        """σ'."""


class LinearAuxiliary(AuxiliarySystem):
    """``σ' = -k_σ σ + g Δ``: σ takes up the error the saturation leaves (see the module docstring
    for why this replaces the printed eqs. 19 and 59)."""

    def rate(self, sigma, k_sigma, g, delta):
        return -k_sigma * sigma + g * delta


class NoAuxiliary(AuxiliarySystem):
    """No auxiliary system: σ stays 0 (the controller ignores saturation)."""

    def rate(self, sigma, k_sigma, g, delta):
        return jnp.zeros_like(sigma)


# --------------------------------------------------------------------------- controller


class BacksteppingState(eqx.Module):
    """Controller state: prefilter states of altitude and speed (value, rate), the auxiliary
    states σ_Φ (ft/s) and σ_δe (rad/s), the adaptive bounds λ̂, and the filter states γ̄, ᾱ (rad),
    q̄ (rad/s)."""

    h_ref: jax.Array
    V_ref: jax.Array
    sigma_Phi: jax.Array
    lam_V: jax.Array
    gamma_f: jax.Array
    alpha_f: jax.Array
    q_f: jax.Array
    lam_gamma: jax.Array
    lam_alpha: jax.Array
    lam_q: jax.Array
    sigma_de: jax.Array


class BacksteppingTerms(eqx.Module):
    """Everything one evaluation of the law computes: errors z, virtual controls, filter errors
    ``e = x̄ - x_d``, filter rates, robust terms ρ, commands (unsaturated), their saturated values
    and excesses Δ = sat(u) - u, the prefiltered references, and the design-model functions."""

    z_V: jax.Array
    z_h: jax.Array
    z_gamma: jax.Array
    z_alpha: jax.Array
    z_q: jax.Array
    gamma_d: jax.Array
    alpha_d: jax.Array
    q_d: jax.Array
    e_gamma: jax.Array
    e_alpha: jax.Array
    e_q: jax.Array
    gamma_f_dot: jax.Array
    alpha_f_dot: jax.Array
    q_f_dot: jax.Array
    rho_V: jax.Array
    rho_gamma: jax.Array
    rho_alpha: jax.Array
    rho_q: jax.Array
    Phi: jax.Array
    Phi_sat: jax.Array
    dPhi: jax.Array
    delta_e: jax.Array
    delta_e_sat: jax.Array
    d_delta_e: jax.Array
    h_d: jax.Array
    hdot_d: jax.Array
    V_d: jax.Array
    Vdot_d: jax.Array
    model: StrictFeedbackTerms


def _robust(lam, c, z, eps):
    return lam * c * z / (jnp.abs(z) + eps)
