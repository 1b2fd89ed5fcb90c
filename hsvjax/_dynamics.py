"""Plant vector field: rigid-body longitudinal dynamics, flexible modes and actuators.

The state is a named pytree (:class:`State`): ``x.h``, ``x.V``, ``x.alpha``, ``x.theta``, ``x.Q``,
``x.eta``/``x.eta_dot`` (one entry per mode) and, when the plant includes them, the actuator states
``x.Phi``/``x.Phi_dot`` (second-order fuel actuator), ``x.delta_e`` (elevator lag) and
``x.delta_c`` (canard lag, only for an independent canard input). Which actuator states exist is
the plant's configuration; an absent one is ``None``.

Inputs (:class:`Inputs`) are the fuel equivalence ratio ``Phi`` and elevator ``delta_e`` (rad),
plus an optional independent canard ``delta_c``. When the state carries actuator states the
inputs are the actuator *commands*; otherwise they act on the airframe directly. The canard
deflection seen by the airframe is ``k_ec * delta_e + delta_c`` (ganging, Parker et al. 2007).

Units: ft, ft/s, rad, rad/s, s.
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax
import jax.numpy as jnp

from . import atmosphere
from ._vehicle import Vehicle


class State(eqx.Module):
    """Named plant state. Angles in rad, h in ft, V in ft/s, Q in rad/s; eta per mode."""

    h: jax.Array
    V: jax.Array
    alpha: jax.Array
    theta: jax.Array
    Q: jax.Array
    eta: jax.Array
    eta_dot: jax.Array
    Phi: jax.Array | None = None
    Phi_dot: jax.Array | None = None
    delta_e: jax.Array | None = None
    delta_c: jax.Array | None = None

    @property
    def gamma(self):
        """Flight-path angle theta - alpha (rad)."""
        return self.theta - self.alpha

    def airframe(self) -> State:
        """The same state without actuator states."""
        return State(self.h, self.V, self.alpha, self.theta, self.Q, self.eta, self.eta_dot)


STATE_FIELDS = tuple(State.__dataclass_fields__)
"""The state's field names in declaration order (the order of ``ravel_pytree`` and of every
linearization's states)."""


class Inputs(eqx.Module):
    """Plant inputs: fuel equivalence ratio, elevator (rad), optional independent canard (rad)."""

    Phi: jax.Array
    delta_e: jax.Array
    delta_c: jax.Array | None = None


class Forces(eqx.Module):
    """Forces and moments (per unit width): thrust T, lift L, drag D (lbf/ft), pitch moment M
    (lbf ft/ft), generalized forces N (one per mode), dynamic pressure qbar (psf), and the
    effective angle of attack alpha_eff seen by the fits (rad)."""

    T: jax.Array
    L: jax.Array
    D: jax.Array
    M: jax.Array
    N: jax.Array
    qbar: jax.Array
    alpha_eff: jax.Array


# Typical magnitude of each state, for solver tolerances and the scaling of linear models.
STATE_SCALES = dict(
    h=1000.0,
    V=100.0,
    alpha=0.01,
    theta=0.01,
    Q=0.01,
    eta=0.1,
    eta_dot=1.0,
    Phi=0.1,
    Phi_dot=1.0,
    delta_e=0.01,
    delta_c=0.01,
)

TYPICAL_SCALES = {
    **STATE_SCALES,
    # outputs
    "gamma": 0.01,
    "Mach": 0.1,
    "qbar": 100.0,
    # inputs: airframe channels, commands through the actuators, setpoints of a closed loop
    "Phi_c": 0.1,
    "delta_e_c": 0.01,
    "delta_c_c": 0.01,
    "V_ref": 100.0,
    "gamma_ref": 0.01,
    "h_ref": 1000.0,
    # controller states of the closed loops (error integrals)
    "int_V": 10.0,
    "int_gamma": 1e-3,
    "int_h": 100.0,
}
"""The one table of typical magnitudes (units of the plant: ft, ft/s, rad, rad/s) of every named
state, input and output: solver tolerances, the balancing of linear models for pole/zero
computations and frequency responses all read it through :func:`typical_scale`."""


def typical_scale(name: str, default: float = 1.0) -> float:
    """Typical magnitude of the state, input or output called ``name``; an indexed name such as
    ``eta2`` or ``eta_dot3`` takes its family's (``eta``, ``eta_dot``); unknown names get
    ``default``."""
    if name in TYPICAL_SCALES:
        return TYPICAL_SCALES[name]
    base = name.rstrip("0123456789")
    if base != name and base in TYPICAL_SCALES:
        return TYPICAL_SCALES[base]
    return default


def state_names(x: State) -> tuple[str, ...]:
    """Names of the entries of the flattened state, in ``jax.flatten_util.ravel_pytree`` order."""
    names = []
    for field in STATE_FIELDS:
        v = getattr(x, field)
        if v is None:
            continue
        if field in ("eta", "eta_dot"):
            names += [f"{field}{i + 1}" for i in range(jnp.shape(v)[-1])]
        else:
            names.append(field)
    return tuple(names)


def state_scale(x: State) -> State:
    """A State of the same structure holding the typical magnitude of each entry."""
    return State(
        **{
            k: None if getattr(x, k) is None else jnp.full(jnp.shape(getattr(x, k)), s)
            for k, s in STATE_SCALES.items()
        }
    )


def canard(veh: Vehicle, delta_e, delta_c):
    """Canard deflection seen by the airframe: ganged ``k_ec * delta_e`` plus the independent input."""
    dc = veh.k_ec * delta_e
    return dc if delta_c is None else dc + delta_c


def forces(veh: Vehicle, x: State, Phi, delta_e, delta_c=None) -> Forces:
    """Forces and moments of the curve-fitted model at airframe state ``x`` and the *actual*
    surface deflections/fuel ratio (rad; ``delta_c`` is the independent canard part)."""
    qbar = atmosphere.dynamic_pressure(x.h, x.V, veh.rho0, veh.h0, veh.hs)
    dc = canard(veh, delta_e, delta_c)
    a = x.alpha + jnp.sum(veh.nu * x.eta, axis=-1)  # aeroelastic coupling (zero for parker2007)
    de = delta_e
    CL = veh.CL_alpha * a + veh.CL_de * de + veh.CL_dc * dc + veh.CL_0
    CD = (
        veh.CD_alpha2 * a**2
        + veh.CD_alpha * a
        + veh.CD_de2 * de**2
        + veh.CD_de * de
        + veh.CD_dc2 * dc**2
        + veh.CD_0
    )
    CM = veh.CM_alpha2 * a**2 + veh.CM_alpha * a + veh.CM_0 + veh.CM_de * de + veh.CM_dc * dc
    b = veh.beta
    T = (qbar / veh.qbar_ref) * (
        (b[..., 0] * Phi + b[..., 1]) * a**3
        + (b[..., 2] * Phi + b[..., 3]) * a**2
        + (b[..., 4] * Phi + b[..., 5]) * a
        + (b[..., 6] * Phi + b[..., 7])
    )
    L = qbar * veh.S * CL
    D = qbar * veh.S * CD
    M = veh.zT * T + qbar * veh.S * veh.cbar * CM
    ar = x.alpha  # generalized forces use the rigid alpha
    N = (
        veh.N_alpha2 * ar**2
        + veh.N_alpha * ar
        + veh.N_0
        + veh.N_de * de
        + veh.N_dc * dc
        + veh.N_Phi * Phi
    )
    if veh.mode_forces_scale_with_qbar:
        N = N * (qbar / veh.qbar_ref)
    return Forces(T=T, L=L, D=D, M=M, N=N, qbar=qbar, alpha_eff=a)


class AbstractSaturation(eqx.Module):
    """How the plant limits an actuator command to its range: a strategy object, as diffrax's
    solvers are. :class:`HardClip` (the physical plant), :class:`SmoothClip` (a C-infinity clip
    for gradient-based tuning) or :class:`NoClip` (the unsaturated plant, for linear models).
    Subclass it with a pure ``__call__(u, lo, hi)`` for another model of the limit."""

    @abc.abstractmethod
    def __call__(self, u, lo, hi):
        """The command ``u`` as the plant applies it, within ``[lo, hi]`` (arrays broadcast)."""


class HardClip(AbstractSaturation):
    """``clip(u, lo, hi)``: the physical limit. Its derivative is zero on a clipped command (the
    true derivative of that plant)."""

    def __call__(self, u, lo, hi):
        return jnp.clip(u, lo, hi)


class SmoothClip(AbstractSaturation):
    """:func:`smooth_clip` with corners of width ``(hi - lo) / sharpness``: equal to ``u`` away
    from the limits, smooth at them, so gradients see a command that reaches a limit. Larger
    ``sharpness`` is closer to :class:`HardClip`."""

    sharpness: float = eqx.field(static=True, default=20.0)

    def __check_init__(self):
        if not (isinstance(self.sharpness, (int, float)) and self.sharpness > 0):
            raise ValueError(f"SmoothClip: sharpness must be a number > 0, got {self.sharpness!r}.")

    def __call__(self, u, lo, hi):
        return smooth_clip(u, lo, hi, self.sharpness)


class NoClip(AbstractSaturation):
    """No limit: the command passes unchanged (the unsaturated plant of a linearization)."""

    def __call__(self, u, lo, hi):
        return u


_SATURATION_NAMES = {"hard": HardClip, "smooth": SmoothClip, "none": NoClip}


def as_saturation(saturation, where: str = "saturation") -> AbstractSaturation:
    """The strategy object of ``saturation``: an :class:`AbstractSaturation` as given, or one of
    the names ``"hard"``, ``"smooth"``, ``"none"`` (accepted for the code written before the
    objects; they mean ``HardClip()``, ``SmoothClip()``, ``NoClip()``). ``ValueError`` otherwise."""
    if isinstance(saturation, AbstractSaturation):
        return saturation
    if isinstance(saturation, str) and saturation in _SATURATION_NAMES:
        return _SATURATION_NAMES[saturation]()
    raise ValueError(
        f"{where}: saturation must be hj.HardClip(), hj.SmoothClip(sharpness) or hj.NoClip() "
        f"(or the names 'hard', 'smooth', 'none'), got {saturation!r}."
    )


def _saturation_key(saturation):
    """The name of a default strategy ("hard", "smooth", "none"), else the object: what sweep
    folders record, so that folders written before the objects existed still resume."""
    sat = as_saturation(saturation)
    for name, cls in _SATURATION_NAMES.items():
        if sat == cls():
            return name
    return sat


def _clip(u, lo, hi, saturation):
    return as_saturation(saturation)(u, lo, hi)


def smooth_clip(u, lo, hi, sharpness=20.0):
    """A C-infinity saturation: equals ``u`` to within ~1e-9 of the range width away from the
    limits, approaches ``lo``/``hi`` smoothly (softplus corners of width ``(hi-lo)/sharpness``)."""
    w = (hi - lo) / sharpness
    upper = u - w * jax.nn.softplus((u - hi) / w)
    return upper + w * jax.nn.softplus((lo - upper) / w)


def actual_inputs(veh: Vehicle, x: State, u: Inputs) -> Inputs:
    """The fuel ratio and deflections the airframe sees: actuator states where the plant has
    them, else the inputs themselves."""
    Phi = u.Phi if x.Phi is None else x.Phi
    de = u.delta_e if x.delta_e is None else x.delta_e
    dc = u.delta_c if x.delta_c is None else x.delta_c
    return Inputs(Phi=Phi, delta_e=de, delta_c=dc)


def limited_inputs(veh: Vehicle, u: Inputs, saturation=HardClip()) -> Inputs:
    """``u`` held within the vehicle's limits by ``saturation`` (Φ in ``[Phi_min, Phi_max]``, δe in
    ``[de_min, de_max]``, δc in ``[dc_min, dc_max]``): the inputs of an airframe without actuator
    states when its scenario has ``input_limits``."""
    sat = as_saturation(saturation)
    return Inputs(
        Phi=sat(u.Phi, veh.Phi_min, veh.Phi_max),
        delta_e=sat(u.delta_e, veh.de_min, veh.de_max),
        delta_c=None if u.delta_c is None else sat(u.delta_c, veh.dc_min, veh.dc_max),
    )


def dynamics(
    t, x: State, u: Inputs, veh: Vehicle, *, saturation: AbstractSaturation | str = HardClip()
) -> State:
    """Time derivative of the plant state (control convention ``(t, x, u, params)``).

    ``saturation`` applies to actuator *commands* when the plant has actuator states
    (:class:`HardClip` to the vehicle's limits, :class:`SmoothClip` for gradient-based tuning, or
    :class:`NoClip`); an airframe without actuator states takes its inputs unclipped (trim checks
    the limits instead).
    """
    del t
    ua = actual_inputs(veh, x, u)
    f = forces(veh, x, ua.Phi, ua.delta_e, ua.delta_c)
    m, g, V, a = veh.m, veh.g, x.V, x.alpha
    gamma = x.theta - x.alpha
    h_dot = V * jnp.sin(gamma)
    V_dot = (f.T * jnp.cos(a) - f.D) / m - g * jnp.sin(gamma)
    alpha_dot = -(f.L + f.T * jnp.sin(a)) / (m * V) + x.Q + (g / V) * jnp.cos(gamma)
    # Flexible modes with inertial coupling psi into pitch:
    #   Iyy Q' = M + psi . eta'',  (I + psi psi^T / Iyy) eta'' = F - psi M / Iyy
    F = -2.0 * veh.zeta * veh.omega * x.eta_dot - veh.omega**2 * x.eta + f.N
    psi = veh.psi
    # The modal mass I + psi psi^T / Iyy is a rank-one update of the identity, so its solve has
    # the closed form of Sherman and Morrison: (I + psi psi^T / Iyy)^-1 b = b - psi (psi . b) /
    # (Iyy + psi . psi). Exact, and no LAPACK call in the vector field (a 3 x 3 LU solve per
    # evaluation cost more than the rest of the plant, and twice as much under jvp).
    b = F - psi * f.M / veh.Iyy
    eta_ddot = b - psi * (jnp.dot(psi, b) / (veh.Iyy + jnp.dot(psi, psi)))
    Q_dot = (f.M + jnp.dot(psi, eta_ddot)) / veh.Iyy
    out = dict(
        h=h_dot, V=V_dot, alpha=alpha_dot, theta=x.Q, Q=Q_dot, eta=x.eta_dot, eta_dot=eta_ddot
    )
    if x.Phi is not None:
        assert x.Phi_dot is not None, "a state with Phi carries Phi_dot"
        wc = veh.Phi_omega
        Phi_c = _clip(u.Phi, veh.Phi_min, veh.Phi_max, saturation)
        out["Phi"] = x.Phi_dot
        out["Phi_dot"] = -2.0 * veh.Phi_zeta * wc * x.Phi_dot - wc**2 * x.Phi + wc**2 * Phi_c
    if x.delta_e is not None:
        de_c = _clip(u.delta_e, veh.de_min, veh.de_max, saturation)
        out["delta_e"] = (de_c - x.delta_e) / veh.tau_de
    if x.delta_c is not None:
        if u.delta_c is None:
            raise ValueError(
                "The plant has a canard actuator state but the inputs have no delta_c."
            )
        dc_c = _clip(u.delta_c, veh.dc_min, veh.dc_max, saturation)
        out["delta_c"] = (dc_c - x.delta_c) / veh.tau_dc
    return State(**out)


def outputs(veh: Vehicle, x: State, u: Inputs, names) -> jax.Array:
    """Selected outputs as an array. Names: V, gamma, h, alpha, theta, Q, eta<i>, eta_dot<i>,
    Mach, qbar, and any actuator state present (Phi, delta_e, ...)."""
    vals = []
    for name in names:
        vals.append(output(veh, x, u, name))
    return jnp.stack(vals, axis=-1)


OUTPUT_NAMES = ("V", "gamma", "h", "alpha", "theta", "Q", "Mach", "qbar", "eta<i>", "eta_dot<i>")


def output(veh: Vehicle, x: State, u: Inputs, name: str):
    """One named output (see :func:`outputs`)."""
    if name == "gamma":
        return x.gamma
    if name == "Mach":
        return atmosphere.mach(x.h, x.V)
    if name == "qbar":
        return atmosphere.dynamic_pressure(x.h, x.V, veh.rho0, veh.h0, veh.hs)
    if name in ("h", "V", "alpha", "theta", "Q", "Phi", "Phi_dot", "delta_e", "delta_c"):
        v = getattr(x, name)
        if v is None:
            raise ValueError(
                f"Output {name!r} needs the {name} actuator state, which this plant lacks."
            )
        return v
    for prefix in ("eta_dot", "eta"):
        if name.startswith(prefix) and name[len(prefix) :].isdigit():
            i = int(name[len(prefix) :]) - 1
            n = jnp.shape(x.eta)[-1]
            if not 0 <= i < n:
                raise ValueError(f"Output {name!r}: the vehicle has modes 1..{n}.")
            return getattr(x, prefix)[..., i]
    raise ValueError(f"Unknown output {name!r}; choose from {OUTPUT_NAMES}.")
