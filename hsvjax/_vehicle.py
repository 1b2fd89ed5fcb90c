"""The vehicle: a pytree of arrays holding every number of the model.

A :class:`Vehicle` is an ``equinox.Module`` whose leaves are float64 arrays, so a batch of
vehicles (an uncertainty ensemble) is simply a Vehicle whose leaves have a leading batch axis, and
derivatives with respect to any coefficient come from ``jax.grad``. Only structure is static: the
preset name, whether the generalized forces scale with dynamic pressure, and the provenance tags.

Provenance tags (docs/model.md): ``P`` published (Parker et al. 2007 or public code built from it),
``W`` derived from numbers printed by Wilcox et al. 2010, ``A`` assumed (with the reason in the source note). Replace the
``A`` numbers with your own vehicle data first.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._config import _require_x64


@dataclass(frozen=True)
class FieldInfo:
    name: str
    unit: str
    kind: str  # "scalar", "beta" (8 thrust coefficients) or "modes" (one per flexible mode)
    description: str


# Every numeric field of a Vehicle, in order, with its unit. Angles are radians; moments are per
# unit width (the model is 2-D, everything per ft of span).
FIELDS: tuple[FieldInfo, ...] = (
    FieldInfo("m", "slug/ft", "scalar", "mass per unit width"),
    FieldInfo("Iyy", "slug ft^2/ft", "scalar", "pitch moment of inertia per unit width"),
    FieldInfo("S", "ft^2/ft", "scalar", "reference area per unit width"),
    FieldInfo("cbar", "ft", "scalar", "mean aerodynamic chord"),
    FieldInfo("zT", "ft", "scalar", "thrust moment arm"),
    FieldInfo("g", "ft/s^2", "scalar", "gravitational acceleration"),
    FieldInfo("rho0", "slug/ft^3", "scalar", "density at h0 of the exponential atmosphere"),
    FieldInfo("h0", "ft", "scalar", "reference altitude of the exponential atmosphere"),
    FieldInfo("hs", "ft", "scalar", "scale height of the exponential atmosphere"),
    FieldInfo("CL_alpha", "1/rad", "scalar", "lift slope C_L^alpha"),
    FieldInfo("CL_de", "1/rad", "scalar", "elevator lift C_L^de"),
    FieldInfo("CL_dc", "1/rad", "scalar", "canard lift C_L^dc"),
    FieldInfo("CL_0", "-", "scalar", "lift at zero alpha C_L^0"),
    FieldInfo("CD_alpha2", "1/rad^2", "scalar", "drag C_D^alpha^2"),
    FieldInfo("CD_alpha", "1/rad", "scalar", "drag C_D^alpha"),
    FieldInfo("CD_de2", "1/rad^2", "scalar", "elevator drag C_D^de^2"),
    FieldInfo("CD_de", "1/rad", "scalar", "elevator drag C_D^de"),
    FieldInfo("CD_dc2", "1/rad^2", "scalar", "canard drag C_D^dc^2"),
    FieldInfo("CD_0", "-", "scalar", "drag at zero alpha C_D^0"),
    FieldInfo("CM_alpha2", "1/rad^2", "scalar", "pitch moment C_M^alpha^2"),
    FieldInfo("CM_alpha", "1/rad", "scalar", "pitch moment C_M^alpha"),
    FieldInfo("CM_0", "-", "scalar", "pitch moment at zero alpha C_M^0"),
    FieldInfo("CM_de", "1/rad", "scalar", "elevator moment c_e"),
    FieldInfo("CM_dc", "1/rad", "scalar", "canard moment c_c"),
    FieldInfo("beta", "lbf/ft/rad^k", "beta", "thrust fit beta_1..beta_8 (at qbar_ref)"),
    FieldInfo(
        "qbar_ref",
        "psf",
        "scalar",
        "dynamic pressure the thrust and mode-force fits are referred to",
    ),
    FieldInfo(
        "k_ec",
        "-",
        "scalar",
        "canard gang gain: canard = k_ec * elevator (+ independent canard input)",
    ),
    FieldInfo("omega", "rad/s", "modes", "natural frequency of each flexible mode"),
    FieldInfo("zeta", "-", "modes", "damping ratio of each flexible mode"),
    FieldInfo("psi", "slug^0.5 ft", "modes", "inertial coupling psi~_i of each mode into pitch"),
    FieldInfo("nu", "rad", "modes", "aeroelastic coupling: alpha_eff = alpha + sum nu_i eta_i"),
    FieldInfo("N_alpha2", "lbf/rad^2", "modes", "generalized force N_i^alpha^2"),
    FieldInfo("N_alpha", "lbf/rad", "modes", "generalized force N_i^alpha"),
    FieldInfo("N_0", "lbf", "modes", "generalized force N_i^0"),
    FieldInfo("N_de", "lbf/rad", "modes", "generalized force N_i^de"),
    FieldInfo("N_dc", "lbf/rad", "modes", "generalized force N_i^dc"),
    FieldInfo("N_Phi", "lbf", "modes", "generalized force N_i^Phi"),
    FieldInfo(
        "Phi_omega", "rad/s", "scalar", "natural frequency of the second-order fuel-ratio actuator"
    ),
    FieldInfo("Phi_zeta", "-", "scalar", "damping ratio of the fuel-ratio actuator"),
    FieldInfo("tau_de", "s", "scalar", "elevator first-order lag time constant"),
    FieldInfo("tau_dc", "s", "scalar", "canard first-order lag time constant"),
    FieldInfo("Phi_min", "-", "scalar", "lower fuel-equivalence-ratio limit"),
    FieldInfo("Phi_max", "-", "scalar", "upper fuel-equivalence-ratio limit"),
    FieldInfo("de_min", "rad", "scalar", "lower elevator limit"),
    FieldInfo("de_max", "rad", "scalar", "upper elevator limit"),
    FieldInfo("dc_min", "rad", "scalar", "lower canard limit"),
    FieldInfo("dc_max", "rad", "scalar", "upper canard limit"),
    FieldInfo(
        "alpha_min", "rad", "scalar", "lower edge of the alpha range the fits were made over"
    ),
    FieldInfo(
        "alpha_max", "rad", "scalar", "upper edge of the alpha range the fits were made over"
    ),
)
FIELD_NAMES = tuple(f.name for f in FIELDS)
_INFO = {f.name: f for f in FIELDS}

_POSITIVE = (
    "m",
    "Iyy",
    "S",
    "cbar",
    "g",
    "rho0",
    "hs",
    "qbar_ref",
    "omega",
    "Phi_omega",
    "tau_de",
    "tau_dc",
)
_NONNEGATIVE = ("zeta", "Phi_zeta")
_ORDERED = (
    ("Phi_min", "Phi_max"),
    ("de_min", "de_max"),
    ("dc_min", "dc_max"),
    ("alpha_min", "alpha_max"),
)
_EXPECTED = {
    "scalar": "one number",
    "beta": "a list of 8 numbers",
    "modes": "a list with one number per flexible mode",
}


def _concrete(x):
    """Return a numpy copy of ``x`` or None when ``x`` is traced (checks then skip)."""
    try:
        return np.asarray(x)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError, TypeError):
        return None


class Vehicle(eqx.Module):
    """Every number of the vehicle model (units in :data:`FIELDS`; ``hj.describe(veh)`` prints them).

    Build one from a preset (``hj.presets.parker2007()``), from a file
    (:func:`load_vehicle`), or directly with keyword arguments (all fields required). Fields of
    kind ``modes`` are arrays with one entry per flexible mode; ``beta`` has 8 entries.

    Raises ``ValueError`` naming the field and the fix for non-positive masses, inertias,
    frequencies or time constants, negative damping, limits in the wrong order, NaN or wrong shapes.
    """

    m: jax.Array
    Iyy: jax.Array
    S: jax.Array
    cbar: jax.Array
    zT: jax.Array
    g: jax.Array
    rho0: jax.Array
    h0: jax.Array
    hs: jax.Array
    CL_alpha: jax.Array
    CL_de: jax.Array
    CL_dc: jax.Array
    CL_0: jax.Array
    CD_alpha2: jax.Array
    CD_alpha: jax.Array
    CD_de2: jax.Array
    CD_de: jax.Array
    CD_dc2: jax.Array
    CD_0: jax.Array
    CM_alpha2: jax.Array
    CM_alpha: jax.Array
    CM_0: jax.Array
    CM_de: jax.Array
    CM_dc: jax.Array
    beta: jax.Array
    qbar_ref: jax.Array
    k_ec: jax.Array
    omega: jax.Array
    zeta: jax.Array
    psi: jax.Array
    nu: jax.Array
    N_alpha2: jax.Array
    N_alpha: jax.Array
    N_0: jax.Array
    N_de: jax.Array
    N_dc: jax.Array
    N_Phi: jax.Array
    Phi_omega: jax.Array
    Phi_zeta: jax.Array
    tau_de: jax.Array
    tau_dc: jax.Array
    Phi_min: jax.Array
    Phi_max: jax.Array
    de_min: jax.Array
    de_max: jax.Array
    dc_min: jax.Array
    dc_max: jax.Array
    alpha_min: jax.Array
    alpha_max: jax.Array
    name: str = eqx.field(static=True, default="custom")
    mode_forces_scale_with_qbar: bool = eqx.field(static=True, default=False)
    provenance: tuple = eqx.field(static=True, default=())

    def __check_init__(self):
        _require_x64()
        if not isinstance(self.name, str):
            raise TypeError(f"Vehicle: name must be a text, got {self.name!r}.")
        if not isinstance(self.mode_forces_scale_with_qbar, (bool, np.bool_)):
            raise TypeError(
                "Vehicle: mode_forces_scale_with_qbar must be True or False, got "
                f"{self.mode_forces_scale_with_qbar!r}."
            )
        values = {}
        for f in FIELDS:
            v = _concrete(getattr(self, f.name))
            if v is None:
                return  # traced construction (inside jit/vmap): checked where it was built
            values[f.name] = v
        n_modes = None
        for f in FIELDS:
            v = values[f.name]
            if not np.issubdtype(v.dtype, np.floating):
                raise ValueError(
                    f"Vehicle field {f.name!r} must be a float array, got dtype {v.dtype}; give "
                    f"floats in {f.unit} (jnp.asarray(value, dtype=float))."
                )
            if np.any(np.isnan(v)):
                raise ValueError(
                    f"Vehicle field {f.name!r} contains NaN; give a finite value in {f.unit}."
                )
            if np.any(np.isinf(v)):
                raise ValueError(
                    f"Vehicle field {f.name!r} is infinite; give a finite value in {f.unit}."
                )
            if f.kind == "beta" and v.shape[-1:] != (8,):
                raise ValueError(
                    f"Vehicle field 'beta' needs 8 thrust coefficients, got shape {v.shape}."
                )
            if f.kind == "modes":
                if v.ndim == 0:
                    raise ValueError(
                        f"Vehicle field {f.name!r} needs one value per flexible mode (an array)."
                    )
                if n_modes is None:
                    n_modes = v.shape[-1]
                elif v.shape[-1] != n_modes:
                    raise ValueError(
                        f"Vehicle field {f.name!r} has {v.shape[-1]} entries but 'omega' has {n_modes}: "
                        "every per-mode field needs one value per flexible mode."
                    )
        for name in _POSITIVE:
            if np.any(values[name] <= 0):
                raise ValueError(
                    f"Vehicle field {name!r} must be positive ({_INFO[name].description}, "
                    f"{_INFO[name].unit}); got {values[name]}."
                )
        for name in _NONNEGATIVE:
            if np.any(values[name] < 0):
                raise ValueError(
                    f"Vehicle field {name!r} must be >= 0 ({_INFO[name].description}); got {values[name]}."
                )
        for lo, hi in _ORDERED:
            if np.any(values[lo] >= values[hi]):
                raise ValueError(
                    f"Vehicle limits in the wrong order: {lo}={values[lo]} must be below "
                    f"{hi}={values[hi]}; swap them."
                )

    @property
    def n_modes(self) -> int:
        return self.omega.shape[-1]

    def is_physical(self) -> jax.Array:
        """Per member (batch shape of ``m``): every field finite, masses, inertias, frequencies
        and time constants positive, damping >= 0, limits in order — the rules of the constructor,
        as a traceable mask. A vehicle edited with ``eqx.tree_at`` or drawn inside ``jit``/``vmap``
        (an uncertainty sample) skips the constructor's checks; this flags it instead."""
        batch = jnp.shape(self.m)
        ok = jnp.ones(batch, dtype=bool)
        for f in FIELDS:
            v = jnp.asarray(getattr(self, f.name))
            good = jnp.isfinite(v)
            if f.name in _POSITIVE:
                good = good & (v > 0)
            elif f.name in _NONNEGATIVE:
                good = good & (v >= 0)
            if f.kind != "scalar":
                good = jnp.all(good, axis=-1)
            ok = ok & jnp.broadcast_to(good, batch)
        for lo, hi in _ORDERED:
            ok = ok & jnp.broadcast_to(
                jnp.asarray(getattr(self, lo)) < jnp.asarray(getattr(self, hi)), batch
            )
        return ok

    def tag(self, field: str) -> tuple[str, str]:
        """Provenance ``(tag, source note)`` of a field ("" if unknown)."""
        for name, tag, note in self.provenance:
            if name == field:
                return tag, note
        return "", ""


def deg(x):
    """Radians to degrees."""
    return x * (180.0 / math.pi)


def rad(x):
    """Degrees to radians."""
    return x * (math.pi / 180.0)
