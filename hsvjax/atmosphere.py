"""Atmosphere: the exponential density of the curve fits and the 1976 U.S. Standard Atmosphere
temperature used for the speed of sound (Mach number only).

All functions are pure ``jax.numpy`` functions of altitude in feet, differentiable and
vectorised (they broadcast over arrays of altitudes).

* Density (slug/ft^3) follows the exponential model the force fits were made with:
  ``rho(h) = rho0 * exp(-(h - h0) / hs)`` with ``rho0 = 6.7429e-5 slug/ft^3``,
  ``h0 = 85,000 ft`` and ``hs = 21,358.8 ft`` by default (a vehicle carries its own copy of
  these three numbers so an uncertainty sweep can perturb them).
* Temperature (K) is the 1976 U.S. Standard Atmosphere: piecewise linear in *geopotential*
  altitude, with the layer base temperatures and lapse rates of the standard. It is valid from
  0 to 84,852 m geopotential (about 278,000 ft); above that it is held at the last layer's value.
  Below sea level it extrapolates the first layer.
* Speed of sound ``a = sqrt(gamma_air * R * T)`` with ``gamma_air = 1.4`` and
  ``R = 287.0531 J/(kg K)``, returned in ft/s.

At 85,000 ft: T = 222.45 K, a = 980.95 ft/s, so V = 7702.0808 ft/s is Mach 7.852.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

FT = 0.3048  # m per ft
G0 = 32.174  # ft/s^2, standard gravity used by the vehicle model
RHO0 = 6.7429e-5  # slug/ft^3
H0 = 85_000.0  # ft
HS = 21_358.8  # ft
GAMMA_AIR = 1.4
R_AIR = 8314.32 / 28.9644  # J/(kg K), 1976 standard: R* / M0
EARTH_RADIUS_M = 6_356_766.0  # m, the standard's effective radius for geopotential altitude

# 1976 U.S. Standard Atmosphere layers: geopotential base altitude (m), base temperature (K).
_LAYER_H = np.array([0.0, 11_000.0, 20_000.0, 32_000.0, 47_000.0, 51_000.0, 71_000.0, 84_852.0])
_LAPSE = np.array([-6.5e-3, 0.0, 1.0e-3, 2.8e-3, 0.0, -2.8e-3, -2.0e-3])  # K/m
_LAYER_T = np.concatenate([[288.15], 288.15 + np.cumsum(_LAPSE * np.diff(_LAYER_H))])


def geopotential_altitude(h):
    """Geopotential altitude (m) of a geometric altitude ``h`` (ft)."""
    z = jnp.asarray(h) * FT
    return EARTH_RADIUS_M * z / (EARTH_RADIUS_M + z)


_LAYER_DH = np.diff(_LAYER_H)


def temperature(h):
    """1976 U.S. Standard Atmosphere temperature (K) at geometric altitude ``h`` (ft)."""
    hp = geopotential_altitude(h)
    # Piecewise linear in geopotential altitude, as a sum over the layers of each lapse rate times
    # the height climbed within that layer: the first layer extrapolates below 0, the last value
    # holds above the top. The same function as interpolating the layer table, without a table
    # search (``jnp.interp``'s searchsorted and gathers cost more than the rest of the atmosphere,
    # and the controllers evaluate it, and its derivative, in every vector-field evaluation).
    hp = jnp.asarray(hp)[..., None]
    climbed = jnp.concatenate(
        [
            jnp.minimum(hp, _LAYER_DH[0]),
            jnp.clip(hp - _LAYER_H[1:-1], 0.0, _LAYER_DH[1:]),
        ],
        axis=-1,
    )
    return _LAYER_T[0] + jnp.sum(_LAPSE * climbed, axis=-1)


def speed_of_sound(h):
    """Speed of sound (ft/s) at geometric altitude ``h`` (ft), 1976 standard temperature."""
    return jnp.sqrt(GAMMA_AIR * R_AIR * temperature(h)) / FT


def density(h, rho0=RHO0, h0=H0, hs=HS):
    """Exponential-model air density (slug/ft^3) at altitude ``h`` (ft)."""
    return rho0 * jnp.exp(-(jnp.asarray(h) - h0) / hs)


def dynamic_pressure(h, V, rho0=RHO0, h0=H0, hs=HS):
    """Dynamic pressure ``0.5 rho V^2`` (psf) at altitude ``h`` (ft) and airspeed ``V`` (ft/s)."""
    return 0.5 * density(h, rho0, h0, hs) * jnp.asarray(V) ** 2


def mach(h, V):
    """Mach number of airspeed ``V`` (ft/s) at altitude ``h`` (ft)."""
    return jnp.asarray(V) / speed_of_sound(h)


def velocity_for_qbar(h, qbar, rho0=RHO0, h0=H0, hs=HS):
    """Airspeed (ft/s) that gives dynamic pressure ``qbar`` (psf) at altitude ``h`` (ft)."""
    return jnp.sqrt(2.0 * jnp.asarray(qbar) / density(h, rho0, h0, hs))
