"""Gain spaces of the scheduled controllers and an envelope objective on the exact linearizations.

* :func:`scheduled_lqi_space` -- the Riccati weights of a :class:`hsvjax.controllers.ScheduledLQI`,
  per design point, as log10 multipliers of the Bryson weights (every point stays an LQR design,
  so every point of the space stabilises the design models);
* :func:`scheduled_hierarchical_space` -- K1..K4 per design point of a
  :class:`hsvjax.controllers.ScheduledHierarchical`;
* :class:`LinearEnvelopeCost` / :func:`linear_envelope_objective` -- a cost over evaluation points
  of the envelope (between and beyond the design points) and an ensemble of perturbed vehicles: for
  each vehicle and point, the exact linearization of that vehicle at its own trim is closed with the
  scheduled gains *interpolated at that point*, and the quadratic cost of unit steps in each
  tracked output is computed in closed form from a Lyapunov equation (the time integral of the
  normalised squared tracking error plus a command-effort term), with a smooth penalty on the
  closed-loop spectral abscissa. It costs linear algebra only (no simulation), so hundreds of
  evaluations take seconds: the objective for comparing optimisers as the number of gains grows.
  Validate tuned schedules in simulation (:class:`hsvjax.tuning.SimulationCost`).
* :class:`CommandLimits` -- an optional term of that cost for the actuator limits the linear model
  does not have: the command histories of the given manoeuvres (steps of the sizes the controller
  must fly, optionally through the reference prefilter), each added to its trim command and
  compared with the vehicle's limits; the time integral of the squared excess, normalised by the
  Bryson command sizes, is added to each point's cost. Without it, the quadratic cost rewards
  high gains that ask for far more than the elevator and fuel ratio can give, and a schedule tuned
  on it departs in nonlinear flight (saturation, integrator wind-up).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._linalg import solve as _solve
from .._linearize import linearize
from .._trim import trim
from .risk import AbstractRisk, Mean
from .spaces import HIERARCHICAL_WIDE, GainSpace

__all__ = [
    "scheduled_lqi_space",
    "scheduled_hierarchical_space",
    "CommandLimits",
    "LinearEnvelopeCost",
    "linear_envelope_objective",
]


def scheduled_lqi_space(
    ctrl, *, states=("V",), bounds=(-2.0, 2.0), free=None, anti_windup=None
) -> GainSpace:
    """Per-design-point Riccati weights of a :class:`hsvjax.controllers.ScheduledLQI`: gains
    ``log10_Qi`` (P, p) on the error integrals, ``log10_R`` (P, m) on the commands and (if
    ``states`` is not empty) ``log10_Q`` (P, len(states)) on the named feedback states (fields such
    as ``"V"``, ``"alpha"``, ``"Q"``), each the log10 of a multiplier of the Bryson weight, within
    ``bounds`` (default a factor 100 either way). The other state weights stay Bryson. Free
    parameters: ``P (p + m + len(states))``, e.g. 1 point with ``states=()``: 4; 6 points: 30;
    20 points: 100.

    ``anti_windup`` (optional, ``(lo, hi)``): also tune the back-calculation rate of the schedule's
    :class:`~hsvjax.controllers.BackCalculation` (give the controller one first,
    :meth:`~hsvjax.controllers.ScheduledLQI.with_anti_windup`), as the gain ``log10_aw``: the log10
    of the rate in 1/s, within ``(lo, hi)`` (e.g. ``(-2, 2)``); one more free parameter."""
    from ..controllers.lqr import BRYSON_INTEGRAL, _field_of, bryson_weights

    base = ctrl.base
    P, n = ctrl.n_points, len(base.state_names)
    m, p = len(base.input_names), len(base.tracked)
    q0 = bryson_weights(base.state_names)
    r0 = bryson_weights(base.input_names)
    qi0 = bryson_weights(base.tracked, BRYSON_INTEGRAL)
    states = tuple(states)
    fields = [_field_of(s) for s in base.state_names]
    unknown = [s for s in states if s not in fields]
    if unknown:
        raise ValueError(
            f"scheduled_lqi_space: states {unknown} are not feedback states of this controller; "
            f"choose from {sorted(set(fields))}."
        )
    # (len(states), n) selection: a named field's multiplier applies to all its entries
    sel = jnp.array([[1.0 if f == s else 0.0 for f in fields] for s in states]).reshape(
        len(states), n
    )
    initial = dict(log10_Qi=jnp.zeros((P, p)), log10_R=jnp.zeros((P, m)))
    if states:
        initial["log10_Q"] = jnp.zeros((P, len(states)))
    lo, hi = bounds
    limits = {k: (lo, hi) for k in initial}
    if anti_windup is not None:
        if ctrl.anti_windup is None:
            raise ValueError(
                "scheduled_lqi_space: anti_windup bounds given, but the controller has no "
                "anti-windup; add it with ctrl.with_anti_windup(gain, lower, upper) first."
            )
        a_lo, a_hi = (float(b) for b in anti_windup)
        if not a_lo < a_hi:
            raise ValueError(f"scheduled_lqi_space: anti_windup bounds {anti_windup} out of order.")
        g_aw = float(ctrl.anti_windup.gain)
        if not g_aw > 0:
            raise ValueError(
                "scheduled_lqi_space: the controller's anti-windup rate is 0; give it a positive "
                "starting rate (1/s) to tune its log10."
            )
        initial["log10_aw"] = jnp.clip(jnp.log10(g_aw), a_lo, a_hi)
        limits["log10_aw"] = (a_lo, a_hi)

    def apply(c, g):
        lq = g["log10_Q"] @ sel if states else jnp.zeros((P, n))
        c = c.with_weights(q0 * 10.0**lq, r0 * 10.0 ** g["log10_R"], qi0 * 10.0 ** g["log10_Qi"])
        if "log10_aw" in g:
            c = eqx.tree_at(lambda c: c.anti_windup.gain, c, 10.0 ** g["log10_aw"])
        return c

    return GainSpace(initial, limits, apply, free)


def scheduled_hierarchical_space(ctrl, *, bounds: dict | None = None, free=None) -> GainSpace:
    """K1..K4 of a :class:`hsvjax.controllers.ScheduledHierarchical`, each a (P,) array over the design
    points, bounded (default :data:`hsvjax.tuning.HIERARCHICAL_WIDE`)."""
    bounds = HIERARCHICAL_WIDE if bounds is None else bounds
    initial = {
        f"K{i + 1}": jnp.clip(ctrl.gains[:, i], bounds[f"K{i + 1}"][0], bounds[f"K{i + 1}"][1])
        for i in range(4)
    }

    def apply(c, g):
        return eqx.tree_at(
            lambda c: c.gains, c, jnp.stack([g[f"K{i + 1}"] for i in range(4)], axis=-1)
        )

    return GainSpace(initial, bounds, apply, free)


def _lyap_kron(Ac, W):
    """``Ac' X + X Ac + W = 0`` (Kronecker form; the reference for :func:`_quadratic_cost`)."""
    n = Ac.shape[-1]
    eye = jnp.eye(n, dtype=Ac.dtype)
    L = jnp.kron(eye, Ac.T) + jnp.kron(Ac.T, eye)
    x = _solve(L, -W.T.reshape(-1, 1))[:, 0]
    X = x.reshape(n, n).T
    return 0.5 * (X + X.T)


def _quadratic_cost(Ac, M, X0):
    """``trace(X0' X X0)`` with ``Ac' X + X Ac + M = 0`` (``int_0^inf |x|_M^2 dt`` summed over the
    initial states in the columns of ``X0``), by the eigendecomposition ``Ac = V L V^-1`` (O(n^3),
    against O(n^6) for the Kronecker form): ``Y = V' X V`` solves ``L Y + Y L + V' M V = 0``
    entry by entry. ``Ac`` must be stable and diagonalisable (closed loops with distinct poles)."""
    lam, V = jax.lax.linalg.eig(Ac, compute_left_eigenvectors=False, enable_eigvec_derivs=True)
    Vinv = jnp.linalg.inv(V)
    Mt = V.T @ M.astype(V.dtype) @ V
    Y = -Mt / (lam[:, None] + lam[None, :])
    Z = Vinv @ X0.astype(V.dtype)
    return jnp.real(jnp.trace(Z.T @ Y @ Z)), jnp.max(jnp.real(lam))


class CommandLimits(eqx.Module):
    """Manoeuvres whose command histories must stay within the actuator limits (module notes), one
    per tracked output of the controller, in its order: ``steps`` the step size of each (plant
    units: ft/s for V, rad for gamma, ft for h), ``omega`` (rad/s) and ``zeta`` the second-order
    reference prefilter of each (``omega = 0``: an unfiltered step), simulated over ``horizon``
    seconds at the exact discretisation step ``dt``. ``weight`` multiplies the normalised excess
    integral (1/s) in each point's cost. ``margin`` (in the limits' units, per input) shrinks the
    limits from both sides. ``lower`` / ``upper`` (per input, (Phi, rad)) give the limits; left
    ``None``, each vehicle's own (``Phi_min``/``Phi_max``, ``de_min``/``de_max``). A scenario's
    tighter limits go here rather than onto the vehicles, whose trims at the evaluation points
    must not be bound by them."""

    steps: tuple = eqx.field(static=True)
    omega: tuple = eqx.field(static=True)
    zeta: tuple = eqx.field(static=True)
    horizon: float = eqx.field(static=True, default=20.0)
    dt: float = eqx.field(static=True, default=0.05)
    weight: float = eqx.field(static=True, default=10.0)
    margin: tuple = eqx.field(static=True, default=(0.0, 0.0))
    lower: tuple | None = eqx.field(static=True, default=None)
    upper: tuple | None = eqx.field(static=True, default=None)

    def __check_init__(self):
        for name, b in (("lower", self.lower), ("upper", self.upper), ("margin", self.margin)):
            if b is not None and len(b) != 2:
                raise ValueError(
                    f"CommandLimits: {name} needs one value per command (Phi, delta_e); got {b}."
                )
        if self.lower is not None and self.upper is not None:
            if any(lo >= hi for lo, hi in zip(self.lower, self.upper)):
                raise ValueError(
                    f"CommandLimits: lower {self.lower} must be below upper {self.upper}."
                )
        p = len(self.steps)
        if len(self.omega) != p or len(self.zeta) != p:
            raise ValueError(
                f"CommandLimits: steps, omega and zeta need one entry per tracked output; got "
                f"{len(self.steps)}, {len(self.omega)}, {len(self.zeta)}."
            )
        if any(o < 0 for o in self.omega) or any(z < 0 for z in self.zeta):
            raise ValueError("CommandLimits: omega and zeta must be >= 0 (omega 0: no prefilter).")
        if not (self.horizon > 0 and 0 < self.dt < self.horizon):
            raise ValueError(
                f"CommandLimits: need horizon > dt > 0; got horizon {self.horizon}, dt {self.dt}."
            )
        if not self.weight >= 0:
            raise ValueError(f"CommandLimits: weight must be >= 0, got {self.weight}.")

    def command_histories(self, Aa, Kf, n, Bff=None, Dff=None):
        """Command deviations ``(p, T, m)`` of the closed loop ``Aa`` (plant states first, then the
        ``p`` error integrals, ``n`` plant states) with ``u = -Kf xi + Dff r``, reference input
        ``Bff r`` to the plant states (both zero by default: the reference enters through the
        integrators only), for each manoeuvre from rest, at times ``dt, 2 dt, ... horizon``."""
        N = Aa.shape[-1]
        p, m = N - n, Kf.shape[0]
        nt = int(round(self.horizon / self.dt))
        Bff = jnp.zeros((n, p), dtype=Aa.dtype) if Bff is None else Bff
        Dff = jnp.zeros((m, p), dtype=Aa.dtype) if Dff is None else Dff

        def one(j):
            # states: xi (N), prefilter output and rate, a constant 1; r_j = x[src] * gain
            Ah = jnp.zeros((N + 3, N + 3), dtype=Aa.dtype).at[:N, :N].set(Aa)
            step, om, ze = self.steps[j], self.omega[j], self.zeta[j]
            if om > 0:
                src, gain = N, 1.0
                Ah = Ah.at[N, N + 1].set(1.0)
                Ah = Ah.at[N + 1, N].set(-(om**2)).at[N + 1, N + 1].set(-2.0 * ze * om)
                Ah = Ah.at[N + 1, N + 2].set(om**2 * step)
            else:
                src, gain = N + 2, step
            Ah = Ah.at[:n, src].set(gain * Bff[:, j]).at[n + j, src].set(-gain)
            Phi = jax.scipy.linalg.expm(Ah * self.dt)
            x0 = jnp.zeros(N + 3, dtype=Aa.dtype).at[N + 2].set(1.0)

            def f(x, _):
                x = Phi @ x
                return x, -Kf @ x[:N] + Dff[:, j] * (gain * x[src])

            return jax.lax.scan(f, x0, None, length=nt)[1]

        return jnp.stack([one(j) for j in range(p)])

    def excess(self, Aa, Kf, n, u_trim, lo, hi, u_scale, Bff=None, Dff=None):
        """The normalised excess integral over the manoeuvres (module notes)."""
        u = self.command_histories(Aa, Kf, n, Bff, Dff) + u_trim
        mg = jnp.asarray(self.margin, dtype=u.dtype)
        over = jax.nn.relu(u - (hi - mg)) + jax.nn.relu((lo + mg) - u)
        return self.weight * self.dt * jnp.sum((over / u_scale) ** 2)


class LinearEnvelopeCost(eqx.Module):
    """The linear envelope objective ``(ctrl, key) -> cost`` (module notes). Arrays: ``A`` (N, E, n,
    n), ``B`` (N, E, n, m), ``C`` (N, E, p, n) -- the reduced linearizations of N vehicles at E
    evaluation points (states as the controller's feedback) -- and ``coords`` (N, E, 2) their
    normalised scheduling coordinates. ``error_scale`` (p,): the tracking error that counts as 1
    (and the size of each unit step); ``effort`` the weight of the squared command change,
    normalised by ``u_scale`` (m,); ``abscissa`` the spectral abscissa (1/s) beyond which the
    stability penalty grows (``penalty`` per 0.01 1/s). ``risk`` aggregates the per-vehicle means
    over the evaluation points (default :class:`~hsvjax.tuning.Mean`). ``limits`` (optional, a
    :class:`CommandLimits`) adds the actuator-limit term; it needs ``u_trim`` (N, E, m), the trim
    commands at each point, and ``u_min`` / ``u_max`` (N, m), each vehicle's limits."""

    A: jax.Array
    B: jax.Array
    C: jax.Array
    coords: jax.Array
    error_scale: jax.Array
    u_scale: jax.Array
    effort: float = 0.1
    abscissa: float = -0.02
    penalty: float = 100.0
    risk: AbstractRisk = Mean()
    limits: CommandLimits | None = None
    u_trim: jax.Array | None = None
    u_min: jax.Array | None = None
    u_max: jax.Array | None = None

    def __check_init__(self):
        if self.limits is not None and any(
            a is None for a in (self.u_trim, self.u_min, self.u_max)
        ):
            raise ValueError(
                "LinearEnvelopeCost: limits need u_trim, u_min and u_max (build the cost with "
                "linear_envelope_objective(..., limits=CommandLimits(...)))."
            )

    def per_point(self, ctrl):
        """Cost of each vehicle at each evaluation point, (N, E)."""
        N, n_e, n, _ = self.A.shape
        p, m = self.C.shape[-2], self.B.shape[-1]
        E = jnp.asarray(ctrl.reference_selection(), dtype=self.A.dtype)
        flat = lambda a: a.reshape((N * n_e,) + a.shape[2:])
        if self.limits is None:
            lim = (jnp.zeros((N, n_e, m)),) * 3
        else:
            per = lambda a: jnp.broadcast_to(a[:, None, :], (N, n_e, m))
            lim = (self.u_trim, per(self.u_min), per(self.u_max))

        def one(args):
            A, B, C, s, u_trim, lo, hi = args
            w = ctrl.interpolation.weights(ctrl.points, s)
            K = jnp.tensordot(w, ctrl.K, axes=1)
            Ki = jnp.tensordot(w, ctrl.K_i, axes=1)
            Aa = jnp.block([[A - B @ K, -B @ Ki], [C, jnp.zeros((p, p))]])
            Kc = jnp.concatenate([K, Ki], axis=1)
            Kf = Kc / self.u_scale[:, None]
            Cz = jnp.concatenate([C, jnp.zeros((p, p))], axis=1) / self.error_scale[:, None]
            M = Cz.T @ Cz + self.effort * Kf.T @ Kf
            # unit steps in each tracked output: xi0 = Aa^-1 [B K E; -I] r, r = error_scale e_j
            # (E: the states that follow the reference, ScheduledLQI.reference_selection)
            BKE = B @ K @ E
            Br = jnp.concatenate([BKE, -jnp.eye(p)], axis=0) * self.error_scale[None, :]
            xi0 = jnp.linalg.solve(Aa, Br)
            J, a = _quadratic_cost(Aa, M, xi0)
            pen = self.penalty * jax.nn.softplus((a - self.abscissa) / 0.01)
            ok = (a < 0.0) & jnp.isfinite(J) & (J > 0)
            if self.limits is not None:
                ex = self.limits.excess(Aa, Kc, n, u_trim, lo, hi, self.u_scale, BKE, K @ E)
                J = J + jnp.where(ok, ex, 0.0)
            return jnp.where(ok, J, 1e3) + pen

        args = (flat(self.A), flat(self.B), flat(self.C), flat(self.coords)) + tuple(map(flat, lim))
        return jax.lax.map(one, args).reshape(N, n_e)

    def __call__(self, ctrl, key=None):
        return self.risk(jnp.mean(self.per_point(ctrl), axis=1))


def linear_envelope_objective(
    ctrl,
    vehicles,
    conditions,
    *,
    risk: AbstractRisk | None = None,
    error_scale=None,
    limits: CommandLimits | None = None,
    **kwargs,
) -> LinearEnvelopeCost:
    """Build a :class:`LinearEnvelopeCost` for the :class:`hsvjax.controllers.ScheduledLQI` ``ctrl``:
    trim each vehicle of the batch ``vehicles`` (leading axis; e.g. from
    :meth:`hsvjax.uncertainty.Model.sample_vehicles`) at each :class:`hsvjax.FlightCondition` of
    ``conditions`` and linearize it there (inputs and tracked outputs of the controller).
    ``error_scale`` default: 10 ft/s for V, 1 deg for gamma, 100 ft for h. ``limits`` (a
    :class:`CommandLimits`) adds the actuator-limit term, with each vehicle's trim commands and its
    limits (``Phi_min``/``Phi_max``, ``de_min``/``de_max``). Raises ``ValueError`` when a vehicle
    cannot be trimmed at a condition (drop that condition)."""
    base = ctrl.base
    names = base.state_names
    default = dict(V=10.0, gamma=math.radians(1.0), h=100.0)
    es = (
        jnp.array([default[t] for t in base.tracked])
        if error_scale is None
        else jnp.asarray(error_scale, dtype=float)
    )
    from ..controllers.lqr import BRYSON_INPUT, _magnitude

    us = jnp.array([_magnitude(s, BRYSON_INPUT) for s in base.input_names])

    def lin_one(veh, cond):
        tp = trim(veh, cond, throw=False)
        lin = linearize(veh, tp, inputs=base.input_names, outputs=base.tracked)
        idx = np.array([lin.state_names.index(s) for s in names])
        return (
            lin.A[idx[:, None], idx[None, :]],
            lin.B[idx, :],
            lin.C[:, idx],
            ctrl.scheduling(tp.x.h, tp.x.V),
            jnp.stack([tp.u.Phi, tp.u.delta_e]),
            tp.converged,
        )

    conditions = list(conditions)
    kinds = {tuple(v is None for v in (c.h, c.V, c.mach, c.qbar)) for c in conditions}
    if len(kinds) != 1:
        raise ValueError(
            "linear_envelope_objective: give every condition the same way (e.g. all mach and qbar)."
        )
    batch = jax.tree_util.tree_map(
        lambda *xs: jnp.stack([jnp.asarray(x, dtype=float) for x in xs]), *conditions
    )
    if limits is not None and len(limits.steps) != len(base.tracked):
        raise ValueError(
            f"linear_envelope_objective: limits give {len(limits.steps)} manoeuvres; the "
            f"controller tracks {base.tracked}, one manoeuvre each."
        )
    if limits is not None and tuple(base.input_names) != ("Phi_c", "delta_e_c"):
        raise ValueError(
            "linear_envelope_objective: limits are for controllers commanding (Phi_c, delta_e_c); "
            f"this one commands {base.input_names}."
        )
    A, B, C, S, U, ok = eqx.filter_jit(
        jax.vmap(jax.vmap(lin_one, in_axes=(None, 0)), in_axes=(0, None))
    )(vehicles, batch)
    bad = ~np.asarray(ok)
    if np.any(bad):
        which = [conditions[j] for j in np.unique(np.nonzero(bad)[1])]
        raise ValueError(
            f"linear_envelope_objective: some vehicles do not trim at {which}; drop those conditions."
        )
    return LinearEnvelopeCost(
        A=A,
        B=B,
        C=C,
        coords=S,
        error_scale=es,
        u_scale=us,
        risk=Mean() if risk is None else risk,
        limits=limits,
        u_trim=None if limits is None else U,
        u_min=None if limits is None else _limits_of(vehicles, limits.lower, "Phi_min", "de_min"),
        u_max=None if limits is None else _limits_of(vehicles, limits.upper, "Phi_max", "de_max"),
        **kwargs,
    )


def _limits_of(vehicles, given, phi: str, de: str):
    """(N, 2) limits of the fuel ratio and the elevator of a vehicle batch (``given`` if not None)."""
    N = jnp.shape(vehicles.m)[0] if jnp.ndim(vehicles.m) else 1
    if given is not None:
        return jnp.broadcast_to(jnp.asarray(given, dtype=float), (N, 2))
    a, b = (jnp.asarray(getattr(vehicles, f), dtype=float) for f in (phi, de))
    return jnp.stack([jnp.broadcast_to(a, (N,)), jnp.broadcast_to(b, (N,))], axis=-1)
