"""Trim: steady (level or constant-gamma) flight of the airframe.

Unknowns alpha, Phi, delta_e and the flexible deflections eta; theta = alpha + gamma, Q = 0,
eta_dot = 0. Solved with ``optimistix.root_find`` (Newton), so derivatives of the trim with respect
to vehicle parameters and the flight condition come from the implicit function theorem.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from . import _linalg, atmosphere
from ._dynamics import Inputs, State, dynamics
from ._vehicle import Vehicle, deg


class TrimResult(eqx.Enumeration):
    """Outcome of a trim. Anything but ``successful`` is a failed or infeasible trim."""

    successful = ""
    not_converged = "trim did not converge (no steady solution near the initial guess)"
    alpha_envelope = "trim angle of attack is outside the curve-fit envelope (alpha_min..alpha_max)"
    Phi_limit = "trim fuel equivalence ratio Phi is outside [Phi_min, Phi_max]"
    delta_e_limit = "trim elevator delta_e is outside [de_min, de_max]"
    altitude_not_found = (
        "no altitude inside the atmosphere model (0 to about 282,000 ft) gives the "
        "requested condition, or it is not finite"
    )
    gamma_range = "the flight-path angle gamma is not finite or not strictly between -90 and 90 deg"
    fit_envelope = (
        "the trim condition is outside the envelope the curve fits are used over: Mach 4 to 16, "
        "qbar 100 to 10,000 psf"
    )


class FlightCondition(eqx.Module):
    """A steady flight condition: altitude ``h`` (ft) with one of ``V`` (ft/s), ``mach`` or
    ``qbar`` (psf); or ``mach`` and ``qbar`` (altitude solved); or ``V`` and ``qbar``. Flight-path
    angle ``gamma`` (rad, default 0: level flight; positive climbs). Fields are arrays, so a batch
    of conditions is a FlightCondition with batched leaves."""

    h: jax.Array | None = None
    V: jax.Array | None = None
    mach: jax.Array | None = None
    qbar: jax.Array | None = None
    gamma: jax.Array = 0.0

    def __init__(self, h=None, V=None, mach=None, qbar=None, gamma=0.0):
        for name, v in (("h", h), ("V", V), ("mach", mach), ("qbar", qbar), ("gamma", gamma)):
            _check_number_type(name, v)
        given = tuple(
            k for k, v in (("h", h), ("V", V), ("mach", mach), ("qbar", qbar)) if v is not None
        )
        if given not in (("h", "V"), ("h", "mach"), ("h", "qbar"), ("mach", "qbar"), ("V", "qbar")):
            raise ValueError(
                f"FlightCondition got {given or 'nothing'}: give h with one of V, mach or qbar; "
                "or mach and qbar (altitude solved); or V and qbar."
            )
        conv = lambda v: None if v is None else jnp.asarray(v, dtype=float)
        self.h, self.V, self.mach, self.qbar = conv(h), conv(V), conv(mach), conv(qbar)
        self.gamma = conv(gamma)
        _check_condition(self)


# Top of the 1976 standard atmosphere's tabulated layers (84,852 m geopotential), in geometric ft.
H_MAX = float(
    atmosphere.EARTH_RADIUS_M * 84_852.0 / (atmosphere.EARTH_RADIUS_M - 84_852.0) / atmosphere.FT
)
_RULES = {
    "h": (0.0, H_MAX, "an altitude in ft from 0 to {hi:,.0f} (the standard atmosphere's range)"),
    "V": (0.0, None, "an airspeed in ft/s above 0"),
    "mach": (0.0, None, "a Mach number above 0"),
    "qbar": (0.0, None, "a dynamic pressure in psf above 0"),
    "gamma": (-np.pi / 2, np.pi / 2, "a flight-path angle in rad strictly between -pi/2 and pi/2"),
}


#: Where trims are trusted: the curve fits are of one vehicle near Mach 8-10 and qbar 2000 psf, and
#: thrust is scaled linearly in qbar away from it. A trim outside this box is flagged
#: ``fit_envelope`` (its numbers are an extrapolation), e.g. Mach 8 at sea level (~95,000 psf).
FIT_ENVELOPE = dict(mach=(4.0, 16.0), qbar=(100.0, 10_000.0))

_UNITS = dict(h="ft", V="ft/s", mach="", qbar="psf", gamma="rad")


def _check_number_type(name, v):
    """TypeError for a text, bool, None-in-a-list or other non-number (no silent coercion:
    ``float(True)`` is 1, and a quoted number in a file is a mistake to report, not to read)."""
    if v is None or isinstance(v, jax.core.Tracer):
        return
    if isinstance(v, (bool, np.bool_, str, bytes)):
        bad = True
    else:
        try:
            kind = np.asarray(v).dtype.kind
        except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
            return
        except (TypeError, ValueError):
            kind = "O"
        bad = kind not in "fiu"
    if bad:
        unit = f" in {_UNITS[name]}" if _UNITS[name] else ""
        raise TypeError(
            f"FlightCondition: {name} must be a number or an array of numbers{unit}, got {v!r}."
        )


def _check_condition(cond):
    """ValueError for a NaN, infinite or out-of-range number of a concrete condition (skipped when
    traced: a batch built inside jit/vmap is flagged by the trim instead)."""
    for name, (lo, hi, what) in _RULES.items():
        v = getattr(cond, name)
        if v is None:
            continue
        try:
            a = np.asarray(v)
        except (
            jax.errors.TracerArrayConversionError,
            jax.errors.ConcretizationTypeError,
            TypeError,
        ):
            return
        with np.errstate(invalid="ignore"):
            low = a < lo if name == "h" else a <= lo
            high = np.zeros_like(low) if hi is None else (a >= hi if name == "gamma" else a > hi)
        bad = (~np.isfinite(a) | low | high).ravel()
        if np.any(bad):
            i = int(np.flatnonzero(bad)[0])
            where = f" (member {i} of the batch)" if a.ndim else ""
            raise ValueError(
                f"FlightCondition: {name} = {a.ravel()[i]}{where} is not {what.format(hi=hi or 0)}."
            )


class TrimPoint(eqx.Module):
    """A trim: airframe state ``x`` (:class:`State`, no actuator states), inputs ``u``
    (:class:`Inputs`), ``result`` (:class:`TrimResult`) and the final scaled residual norm."""

    x: State
    u: Inputs
    result: TrimResult
    residual: jax.Array

    @property
    def converged(self):
        """True where the trim converged and is feasible (per member for a batch)."""
        return self.result == TrimResult.successful

    def state(self, *, phi_actuator=False, surface_actuators=False, canard_actuator=False) -> State:
        """The trim state with the chosen actuator states appended, at rest at the trim inputs."""
        x = self.x
        return State(
            x.h,
            x.V,
            x.alpha,
            x.theta,
            x.Q,
            x.eta,
            x.eta_dot,
            Phi=self.u.Phi if phi_actuator else None,
            Phi_dot=jnp.zeros_like(self.u.Phi) if phi_actuator else None,
            delta_e=self.u.delta_e if surface_actuators else None,
            delta_c=(
                self.u.delta_c if self.u.delta_c is not None else jnp.zeros_like(self.u.delta_e)
            )
            if canard_actuator
            else None,
        )

    def to_control(self, *, inputs=("Phi", "delta_e"), **state_options):
        """The trim as python-control's ``OperatingPoint``: the state vector in the order of
        :func:`hsvjax.linearize`'s ``state_names`` (``state_options`` as :meth:`state`: the
        actuator states to include) and the inputs named by ``inputs`` (``Phi``, ``delta_e``,
        ``delta_c``). One trim only (index a batch first); needs python-control."""
        try:
            import control
        except ImportError as err:  # pragma: no cover - depends on the environment
            raise ImportError("to_control() needs python-control: pip install control") from err
        from jax.flatten_util import ravel_pytree

        if np.ndim(self.x.h) != 0:
            raise ValueError("TrimPoint.to_control() converts one trim; index the batch first.")
        bad = [n for n in inputs if n not in ("Phi", "delta_e", "delta_c")]
        if bad:
            raise ValueError(
                f"TrimPoint.to_control: unknown input(s) {bad}; choose from Phi, delta_e, delta_c."
            )
        u = {
            "Phi": self.u.Phi,
            "delta_e": self.u.delta_e,
            "delta_c": 0.0 if self.u.delta_c is None else self.u.delta_c,
        }
        x = np.asarray(ravel_pytree(self.state(**state_options))[0])
        return control.OperatingPoint(x, np.array([float(u[n]) for n in inputs]))

    def summary(self) -> str:
        """A readable one-vehicle summary (degrees for angles)."""
        x, u = self.x, self.u
        eta = ", ".join(f"{float(e):.4f}" for e in np.ravel(x.eta))
        return (
            f"h = {float(x.h):,.1f} ft, V = {float(x.V):.4f} ft/s, Mach = "
            f"{float(atmosphere.mach(x.h, x.V)):.4f}, gamma = {float(deg(x.gamma)):.4f} deg\n"
            f"alpha = {float(deg(x.alpha)):.5f} deg, Phi = {float(u.Phi):.6f}, delta_e = "
            f"{float(deg(u.delta_e)):.5f} deg, eta = ({eta}); result: "
            f"{TrimResult[self.result] or 'successful'}"
        )


def _resolve_condition(veh: Vehicle, cond: FlightCondition):
    """Altitude and airspeed of a condition, and whether an altitude solve succeeded."""
    ok = jnp.asarray(True)
    if cond.h is not None:
        h = cond.h
        if cond.V is not None:
            V = cond.V
        elif cond.mach is not None:
            V = cond.mach * atmosphere.speed_of_sound(h)
        else:
            V = atmosphere.velocity_for_qbar(h, cond.qbar, veh.rho0, veh.h0, veh.hs)
    elif cond.V is not None:
        assert cond.qbar is not None  # FlightCondition: two of (h, V, mach, qbar)
        V = cond.V
        h = veh.h0 - veh.hs * jnp.log(2.0 * cond.qbar / (veh.rho0 * V**2))
    else:

        def fn(y, args):
            mach, qbar = args
            hh = y * 1e4
            q = atmosphere.dynamic_pressure(
                hh, mach * atmosphere.speed_of_sound(hh), veh.rho0, veh.h0, veh.hs
            )
            return jnp.log(q / qbar)

        assert cond.qbar is not None and cond.mach is not None
        # Initial guess: exponential density with a = 980 ft/s.
        h_guess = veh.h0 - veh.hs * jnp.log(2.0 * cond.qbar / (veh.rho0 * (980.0 * cond.mach) ** 2))
        sol = optx.root_find(
            fn,
            optx.Newton(rtol=1e-13, atol=1e-13, linear_solver=_linalg.LU()),
            h_guess / 1e4,
            (cond.mach, cond.qbar),
            throw=False,
            max_steps=50,
            adjoint=optx.ImplicitAdjoint(linear_solver=_linalg.LU()),
        )
        h = sol.value * 1e4
        ok = sol.result == optx.RESULTS.successful
        V = cond.mach * atmosphere.speed_of_sound(h)
    # An altitude outside the atmosphere model (e.g. a Mach/qbar pair met only below sea level) or
    # a non-finite airspeed is an infeasible condition, flagged like a failed altitude solve.
    ok = ok & jnp.isfinite(h) & (h >= 0.0) & (h <= H_MAX) & jnp.isfinite(V) & (V > 0.0)
    return h, V, ok


def _residual(z, args):
    veh, h, V, gamma, delta_c = args
    n = veh.omega.shape[-1]
    alpha, Phi, de, eta = z[0], z[1], z[2], z[3:]
    x = State(h, V, alpha, alpha + gamma, jnp.zeros_like(alpha), eta, jnp.zeros(n))
    dx = dynamics(0.0, x, Inputs(Phi, de, delta_c), veh)
    return jnp.concatenate([jnp.stack([dx.V / veh.g, dx.alpha, dx.Q]), dx.eta_dot / veh.omega**2])


@eqx.filter_jit
def _trim_core(veh, cond, delta_c, rtol, atol, max_steps):
    h, V, alt_ok = _resolve_condition(veh, cond)
    gamma = cond.gamma
    n = veh.omega.shape[-1]
    z0 = jnp.concatenate([jnp.array([0.03, 0.3, 0.2]), jnp.zeros(n)])
    # LU one member at a time under vmap, in the Newton steps and the implicit derivative
    # (hsvjax/_linalg.py: batched LAPACK calls can deadlock XLA's CPU thread pool)
    solver = optx.Newton(rtol=rtol, atol=atol, linear_solver=_linalg.LU())
    args = (veh, h, V, gamma, delta_c)
    adjoint = optx.ImplicitAdjoint(linear_solver=_linalg.LU())
    sol = optx.root_find(
        _residual, solver, z0, args, throw=False, max_steps=max_steps, adjoint=adjoint
    )
    z = sol.value
    res = jnp.max(jnp.abs(_residual(z, args)))
    alpha, Phi, de, eta = z[0], z[1], z[2], z[3:]
    x = State(h, V, alpha, alpha + gamma, jnp.zeros_like(alpha), eta, jnp.zeros(n))
    u = Inputs(Phi, de, delta_c)
    converged = (sol.result == optx.RESULTS.successful) & jnp.all(jnp.isfinite(z)) & (res < 1e-8)
    # Checks that hold under jit/vmap, where FlightCondition's own checks are skipped (a condition
    # built from traced numbers): gamma's range, and the envelope of the fits.
    gamma_ok = jnp.isfinite(gamma) & (jnp.abs(gamma) < jnp.pi / 2)
    mach = atmosphere.mach(h, V)
    qbar = atmosphere.dynamic_pressure(h, V, veh.rho0, veh.h0, veh.hs)
    (m_lo, m_hi), (q_lo, q_hi) = FIT_ENVELOPE["mach"], FIT_ENVELOPE["qbar"]
    inside = (mach >= m_lo) & (mach <= m_hi) & (qbar >= q_lo) & (qbar <= q_hi)
    R = TrimResult
    checks = (  # in order: the first that fails names the result
        (~gamma_ok, R.gamma_range),
        (~alt_ok, R.altitude_not_found),
        (~converged, R.not_converged),
        ((alpha < veh.alpha_min) | (alpha > veh.alpha_max), R.alpha_envelope),
        ((Phi < veh.Phi_min) | (Phi > veh.Phi_max), R.Phi_limit),
        ((de < veh.de_min) | (de > veh.de_max), R.delta_e_limit),
        (~inside, R.fit_envelope),
    )
    result = R.successful
    for bad, code in reversed(checks):
        result = R.where(bad, code, result)
    return TrimPoint(x=x, u=u, result=result, residual=res)


def trim(
    veh: Vehicle,
    condition: FlightCondition,
    *,
    delta_c=None,
    throw: bool = True,
    rtol: float = 1e-12,
    atol: float = 1e-12,
    max_steps: int = 64,
) -> TrimPoint:
    """Trim the airframe in steady flight.

    Arguments:
        veh: the vehicle.
        condition: a :class:`FlightCondition` (altitude/speed and flight-path angle).
        delta_c: fixed independent canard deflection (rad) when the plant has an independent
            canard input; ``None`` (default) for a ganged or absent canard (``k_ec`` of the vehicle).
        throw: raise ``ValueError`` (eagerly, with the offending values) or an equinox runtime
            error (under jit/vmap) when the trim fails or is infeasible. With ``throw=False`` the
            :class:`TrimPoint` is returned with ``result`` naming the violated limit.
        rtol, atol, max_steps: Newton tolerances and iteration cap.

    Returns a :class:`TrimPoint`. Works under ``jax.vmap`` (use ``throw=False`` to get per-member
    results) and ``jax.grad`` (implicit differentiation). Besides the solve and the limits, the
    result flags a flight-path angle that is not finite or not within (-90, 90) deg
    (``gamma_range``) and a condition outside :data:`FIT_ENVELOPE` (``fit_envelope``), per member
    and under ``jit``, where :class:`FlightCondition` cannot check traced numbers itself.
    """
    if not isinstance(condition, FlightCondition):
        raise TypeError("trim(veh, condition): condition must be an hsvjax.FlightCondition.")
    if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
        raise ValueError(f"trim: max_steps must be an integer >= 1, got {max_steps!r}.")
    for name, tol in (("rtol", rtol), ("atol", atol)):
        if isinstance(tol, bool) or (
            isinstance(tol, (int, float)) and not (np.isfinite(tol) and tol > 0)
        ):
            raise ValueError(f"trim: {name} must be a finite number > 0, got {tol!r}.")
    if delta_c is not None:
        delta_c = jnp.asarray(delta_c, dtype=float)
    tp = _trim_core(veh, condition, delta_c, rtol, atol, max_steps)
    if throw:
        if tp.result.is_traced():
            tp = tp.result.error_if(tp, tp.result != TrimResult.successful)
        else:
            _raise_if_failed(veh, tp)
    return tp


def _raise_if_failed(veh, tp):
    bad = np.asarray(tp.result != TrimResult.successful)
    if not bad.any():
        return
    codes = np.atleast_1d(np.asarray(tp.result._value))
    idx = int(np.flatnonzero(np.atleast_1d(bad))[0])
    code = codes[idx]
    msg = TrimResult._index_to_message[int(code)]
    pick = lambda a: float(np.atleast_1d(np.asarray(a))[idx if np.ndim(a) else 0])
    detail = (
        f"h = {pick(tp.x.h):,.0f} ft, V = {pick(tp.x.V):.1f} ft/s, "
        f"alpha = {deg(pick(tp.x.alpha)):.3f} deg, Phi = {pick(tp.u.Phi):.4f}, "
        f"delta_e = {deg(pick(tp.u.delta_e)):.3f} deg"
    )
    limits = {
        int(
            TrimResult.alpha_envelope._value
        ): f"alpha range [{deg(float(np.min(veh.alpha_min))):.1f}, {deg(float(np.max(veh.alpha_max))):.1f}] deg",
        int(
            TrimResult.Phi_limit._value
        ): f"Phi range [{float(np.min(veh.Phi_min))}, {float(np.max(veh.Phi_max))}]",
        int(
            TrimResult.delta_e_limit._value
        ): f"delta_e range [{deg(float(np.min(veh.de_min))):.1f}, {deg(float(np.max(veh.de_max))):.1f}] deg",
    }
    extra = f" (limit: {limits[int(code)]})" if int(code) in limits else ""
    if int(code) == int(TrimResult.fit_envelope._value):
        qbar = atmosphere.dynamic_pressure(tp.x.h, tp.x.V, veh.rho0, veh.h0, veh.hs)
        extra = (
            f" (this condition: Mach {pick(atmosphere.mach(tp.x.h, tp.x.V)):.2f}, qbar "
            f"{pick(qbar):,.0f} psf)"
        )
    where = f" for member {idx} of the batch" if bad.ndim and bad.size > 1 else ""
    raise ValueError(
        f"Trim failed{where}: {msg}{extra}. Solution found: {detail}. Choose a flight condition "
        "inside the envelope (85,000-135,000 ft, qbar 500-2000 psf), or pass throw=False to get a "
        "flagged TrimPoint instead."
    )
