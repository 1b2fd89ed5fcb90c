"""Physical uncertain quantities mapped onto the vehicle (fuel fraction → mass and inertia,
structural temperature → mode frequencies) and the thesis' Table 5.1 as a :class:`Model`."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .._vehicle import Vehicle
from ..thermoelastic import REFERENCE_TEMPERATURE, TABLE_FREQUENCIES, TABLE_TEMPERATURES
from ..thermoelastic import mode_frequencies as mode_frequencies
from .distributions import Distribution, Normal, Uniform
from .models import Derived, Model, _update, normal, uniform

__all__ = [
    "EMPTY_MASS_FRACTION",
    "NOMINAL_FUEL_FRACTION",
    "fuel_scale",
    "fuel_mass_map",
    "mode_frequencies",
    "temperature_mode_map",
    "fuel_fraction",
    "structural_temperature",
    "table_5_1",
]

EMPTY_MASS_FRACTION = 0.45
"""Mass (and pitch inertia) of the vehicle with no fuel, as a fraction of the full vehicle's (fuel
is more than half of the full vehicle's weight; see docs/model.md#parameter-variations)."""

NOMINAL_FUEL_FRACTION = 0.5
"""Fuel fraction of the presets: ``three_mode`` is the 50 %-fuel vehicle."""


def fuel_scale(fraction, nominal=NOMINAL_FUEL_FRACTION):
    """Mass (and pitch-inertia) factor of a vehicle with fuel fraction ``fraction`` relative to the
    same vehicle at ``nominal`` fuel: ``(e + (1 - e) f) / (e + (1 - e) f_nominal)`` with ``e`` =
    :data:`EMPTY_MASS_FRACTION` (1 at the nominal fraction; ``e / 0.725`` empty, ``1 / 0.725``
    full for the 50 %-fuel presets)."""
    e = EMPTY_MASS_FRACTION
    return (e + (1.0 - e) * fraction) / (e + (1.0 - e) * nominal)


def fuel_mass_map(veh: Vehicle, fraction, base: Vehicle) -> Vehicle:
    """Fuel fraction (0 empty … 1 full) → ``m`` and ``Iyy``: the base vehicle carries
    :data:`NOMINAL_FUEL_FRACTION` of its fuel; both scale by :func:`fuel_scale` (the other factors
    on ``m``/``Iyy`` in the model multiply on top)."""
    s = fuel_scale(fraction)
    return eqx.tree_at(lambda v: (v.m, v.Iyy), veh, (veh.m * s, veh.Iyy * s))


# Wilcox et al. 2010, Table 1 (one copy: hsvjax.thermoelastic's), as arrays, mean temperatures
# 300 ... 700 degF (linear nose-to-tail profiles 500/100 ... 900/500 degF), one row per mode.
THERMAL_MEAN_T = np.asarray(TABLE_TEMPERATURES)
THERMAL_OMEGA = np.asarray(TABLE_FREQUENCIES)
THERMAL_REFERENCE_MEAN_T = REFERENCE_TEMPERATURE  # the 700/300 degF profile of the presets' omega
NOSE_TO_TAIL_DROP = 400.0  # degF, every profile of the table


def temperature_mode_map(veh: Vehicle, temperature, base: Vehicle) -> Vehicle:
    """Structural temperature (°F) → mode frequencies. The temperature is read as the *nose*
    temperature of a linear profile with a 400 °F nose-to-tail drop (as every profile of Wilcox et al.'s
    table), so the mean temperature is ``temperature - 200``; each ωi is scaled by
    ω_table_i(mean) / ω_table_i(500 °F) (the presets' ω are given at the 700/300 °F profile).
    Vehicles with more modes than the table keep the extra ones."""
    ratio = mode_frequencies(temperature - 0.5 * NOSE_TO_TAIL_DROP) / mode_frequencies(
        THERMAL_REFERENCE_MEAN_T
    )
    n = min(veh.n_modes, ratio.shape[0])
    ones = jnp.ones(veh.n_modes - n)
    return eqx.tree_at(lambda v: v.omega, veh, veh.omega * jnp.concatenate([ratio[:n], ones]))


def fuel_fraction(
    dist: Distribution | None = None, *, name="fuel_fraction", nominal=NOMINAL_FUEL_FRACTION
) -> Derived:
    """Fuel fraction, default U(0, 1), mapped by :func:`fuel_mass_map`; nominal 0.5 (the presets'
    fuel, i.e. the unperturbed preset)."""
    return Derived(
        name,
        Uniform(0.0, 1.0) if dist is None else dist,
        fuel_mass_map,
        nominal,
        "fuel fraction (0 empty, 1 full) -> m, Iyy",
    )


def structural_temperature(
    dist: Distribution | None = None, *, name="T_struct", nominal=700.0
) -> Derived:
    """Structural temperature in °F, default U(480, 790), mapped by :func:`temperature_mode_map`;
    nominal 700 °F (the reference profile of the presets' mode frequencies)."""
    return Derived(
        name,
        Uniform(480.0, 790.0) if dist is None else dist,
        temperature_mode_map,
        nominal,
        "structural (nose) temperature, degF -> mode frequencies",
    )


def table_5_1(level: str = "2%") -> Model:
    """Table 5.1 of the robustness thesis on hierarchical control (docs/references.md) mapped onto
    the curve-fitted model (CFM) of this library.

    ``level="2%"``: the table as printed; ``level="20%"``: every *normal* standard deviation raised to
    20 % of nominal (the thesis' large-uncertainty case; the uniforms are unchanged). Normals are
    truncated at ±4 σ so every scale factor stays positive (changes the standard deviation by
    < 0.1 %). All inputs except ``T_struct`` (°F) and ``fuel_fraction`` are multiplicative factors
    with nominal 1.

    The thesis' physics-model parameters have no one-to-one counterpart in the CFM; the mapping used
    here (an assumption, the CFM parameter each one moves most directly):

    ============ =========================== =============================================
    input        distribution                CFM parameters (multiplied by the factor)
    ============ =========================== =============================================
    T_struct     U(480, 790) °F              ω_i via Wilcox et al.'s thermal table (nose temp.)
    fuel_fraction U(0, 1)                    m, I_yy: 0.62× (empty) to 1.38× (full) the 50 % one
    zeta         N, σ 20 %                   ζ_i (all modes)
    Iyy          N, σ 2 %                    I_yy
    gamma_air    N, σ 2 %                    C_L^α, C_D^α, C_D^α² (shock strength)
    T_inf        N, σ 2 %                    ρ0 divided by the factor (ρ = P/RT)
    P_inf        N, σ 2 %                    ρ0
    mu           N, σ 2 %                    C_D^0 (skin friction)
    cp           N, σ 2 %                    Φ-proportional thrust β's divided by the factor
    eta_c        N, σ 2 %                    Φ-proportional thrust β's (β1, β3, β5, β7)
    eta_n        N, σ 2 %                    all thrust β's
    H_f          U(1.00, 1.05)               Φ-proportional thrust β's
    mdot         N, σ 2 %                    all thrust β's
    P2_shock     N, σ 2 %                    C_L^0, C_L^α, C_L^δe, C_L^δc (lower-surface pressure)
    T2_shock     N, σ 2 %                    C_D^α, C_D^α² (pressure drag)
    P2_exp       N, σ 2 %                    C_M^0, C_M^α², C_M^δe, C_M^δc (upper surface / moment)
    T2_exp       N, σ 2 %                    C_D^0, C_D^δe, C_D^δe², C_D^δc²
    unsteady     N, σ 5 %                    C_M^α (the CFM has no α̇/Q terms)
    N_gen        N, σ 5 %                    all generalized-force coefficients N_i
    ============ =========================== =============================================
    """
    if level not in ("2%", "20%"):
        raise ValueError(f"table_5_1(level=...): choose '2%' or '20%', got {level!r}.")
    big = level == "20%"
    pct = lambda p: 20.0 if big else p
    inputs = [
        structural_temperature(),
        fuel_fraction(),
        normal("zeta", 20.0, ("zeta",), description="structural damping ratio"),
        normal("Iyy", pct(2.0), ("Iyy",), description="pitch moment of inertia"),
        normal(
            "gamma_air",
            pct(2.0),
            ("CL_alpha", "CD_alpha", "CD_alpha2"),
            description="ratio of specific heats",
        ),
        Derived(
            "T_inf", Normal(1.0, pct(2.0) / 100, 4.0), _divide_rho0, None, "atmospheric temperature"
        ),
        normal("P_inf", pct(2.0), ("rho0",), description="atmospheric pressure"),
        normal("mu", pct(2.0), ("CD_0",), description="viscosity of air"),
        Derived(
            "cp",
            Normal(1.0, pct(2.0) / 100, 4.0),
            _divide_thrust_phi,
            None,
            "specific heat at constant pressure",
        ),
        normal("eta_c", pct(2.0), ("thrust_phi",), description="combustion efficiency"),
        normal("eta_n", pct(2.0), ("thrust",), description="nozzle efficiency"),
        uniform("H_f", 1.00, 1.05, ("thrust_phi",), nominal=1.0, description="heating value of H2"),
        normal("mdot", pct(2.0), ("thrust",), description="engine mass flow"),
        normal("P2_shock", pct(2.0), ("lift",), description="pressure after the oblique shock"),
        normal(
            "T2_shock",
            pct(2.0),
            ("CD_alpha", "CD_alpha2"),
            description="temperature after the oblique shock",
        ),
        normal(
            "P2_exp",
            pct(2.0),
            ("CM_0", "CM_alpha2", "CM_de", "CM_dc"),
            description="pressure after the expansion fan",
        ),
        normal(
            "T2_exp",
            pct(2.0),
            ("CD_0", "CD_de", "CD_de2", "CD_dc2"),
            description="temperature after the expansion fan",
        ),
        normal("unsteady", pct(5.0), ("CM_alpha",), description="unsteady (piston-theory) effects"),
        normal("N_gen", pct(5.0), ("modal_forces",), description="generalized forces"),
    ]
    return Model(inputs, name=f"table_5_1-{level}")


def _divide_rho0(veh, factor, base):
    """Atmospheric temperature factor: density ρ0 divided by it (ρ = P / (R T))."""
    return eqx.tree_at(lambda v: v.rho0, veh, veh.rho0 / factor)


def _divide_thrust_phi(veh, factor, base):
    """c_p factor: the heat added per unit Φ scales like 1 / c_p (the thesis' eq. 5.11), so the
    Φ-proportional thrust coefficients are divided by it."""
    return _update(veh, "beta", (0, 2, 4, 6), 1.0 / factor, "scale")
