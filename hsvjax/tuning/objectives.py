"""Differentiable tuning objectives.

An *objective* is a pure function ``objective(ctrl, key) -> cost`` of the controller (and, for
resampled ensembles, a key). A *per-vehicle cost* ``cost(ctrl, veh)`` becomes one through
:class:`Nominal` (one vehicle) or :class:`Ensemble` (a batch of vehicles and a risk measure):

* :class:`SimulationCost` — tracking, effort, saturation, flexible excitation and departure of a
  closed-loop simulation of a scenario (:class:`CostWeights`);
* :class:`LyapunovCost` — the Lyapunov-derivative criterion of the hierarchical laws over a grid of
  conditions, with smooth penalties (:func:`lyapunov_objective`).

Everything is differentiable and vmappable over gains.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp

from .. import atmosphere
from .._dynamics import AbstractSaturation, SmoothClip
from .._simulate import Simulation, simulate
from .._vehicle import Vehicle
from .lyapunov import lyapunov_criterion
from .risk import AbstractRisk, Mean

__all__ = [
    "CostWeights",
    "SimulationCost",
    "LyapunovCost",
    "lyapunov_objective",
    "Nominal",
    "Ensemble",
]


def _softplus(x, width):
    return width * jax.nn.softplus(x / width)


class LyapunovCost(eqx.Module):
    """The Lyapunov-derivative criterion of the hierarchical laws (:func:`lyapunov_criterion`) of a
    controller on a plant vehicle, ``cost(ctrl, veh)``, with its constraints as smooth penalties::

        J = mean(c(V', v_scale)) + w_vdot * mean(p(V' + margin, v_scale))
            + w_de * mean(p(|delta_e| - 20 deg, angle_cap)) + w_ar * mean(p(alpha_r - 10 deg, angle_cap))

    with ``c(x, s) = s asinh(x / s)`` and ``p(x, s) = s log(1 + softplus(x) / s)`` (softplus of
    width ``width``; degrees for the angles). Both are the identity (resp. the softplus) for values
    small against ``s`` and grow only logarithmically beyond. That is the one change to the thesis'
    mean V': near singular conditions of a law (a denominator of its alpha_r or elevator solution
    through zero) V' runs to ±1e8, and a plain mean then rewards gains for *being* near a
    singularity; the compression keeps ordinary conditions' V' as they are, caps what one condition
    can contribute in practice, and keeps a non-zero gradient everywhere (a hard cap would not).
    The hard criterion of the same gains is :meth:`report`."""

    grid: object
    v_scale: float = 10.0
    w_vdot: float = 100.0
    w_de: float = 10.0
    w_ar: float = 10.0
    margin: float = 1e-3
    width: float = 0.1
    angle_cap: float = 10.0

    def terms(self, ctrl, veh):
        c = lyapunov_criterion(ctrl, veh, self.grid)
        deg = 180.0 / math.pi
        # logarithmic compression beyond the scale: linear for small values, log for blow-ups
        compress = lambda x, s: s * jnp.arcsinh(x / s)
        vdot = compress(c.vdot, self.v_scale)
        pen = lambda x, s: s * jnp.log1p(_softplus(x, self.width) / s)
        return dict(
            mean_vdot=jnp.mean(vdot),
            vdot_penalty=self.w_vdot * jnp.mean(pen(vdot + self.margin, self.v_scale)),
            de_penalty=self.w_de * jnp.mean(pen(jnp.abs(c.delta_e) * deg - 20.0, self.angle_cap)),
            alpha_r_penalty=self.w_ar * jnp.mean(pen(c.alpha_r * deg - 10.0, self.angle_cap)),
        )

    def __call__(self, ctrl, veh):
        t = self.terms(ctrl, veh)
        total = sum(t.values())
        return jnp.where(jnp.isfinite(total), total, 1e6)

    def report(self, ctrl, veh):
        return lyapunov_criterion(ctrl, veh, self.grid)


def lyapunov_objective(veh: Vehicle, grid, **weights) -> Nominal:
    """The penalised Lyapunov criterion (:class:`LyapunovCost`) on the plant ``veh``: an objective
    ``(ctrl, key) -> cost``; ``.report(ctrl)`` gives the hard criterion, ``.terms(ctrl)`` the parts."""
    return Nominal(LyapunovCost(grid, **weights), veh)


class CostWeights(eqx.Module):
    """Weights and normalisations of :class:`SimulationCost` (all costs are time averages, i.e.
    integrals divided by the duration).

    ``tracked``: ``{output: scale}`` — outputs ``gamma`` (rad), ``mach``, ``V`` (ft/s), ``h`` (ft)
    with the error that counts as 1 (e.g. 1 deg for gamma on the γ step). ``effort``: weight of the squared
    command deviations from trim, each normalised by its limit range. ``saturation``: weight of the
    (smoothly counted) share of time a command is beyond its limit. ``flex``: weight of the
    squared flexible-state deviations from trim, normalised by ``flex_scale``. ``departure``: cost
    per unit of the share of the run lost to a departure (and of a smooth barrier that starts
    ``alpha_margin`` rad inside the angle-of-attack limits). ``excess``: weight of the time average
    of the squared excess of each command beyond its limits, normalised by the limits' half range
    (a smooth penalty that keeps a tuned law off its limits, where ``saturation`` only counts the
    time there); the limits are ``excess_limits = ((Phi_min, delta_e_min), (Phi_max,
    delta_e_max))`` (rad for the elevator) when given (e.g. an envelope's operating limits, tighter
    than a plant's), else the plant's."""

    tracked: dict = eqx.field(
        static=True, default_factory=lambda: {"gamma": math.radians(1.0), "mach": 0.01}
    )
    effort: float = 0.01
    saturation: float = 1.0
    flex: float = 0.01
    flex_scale: float = 1.0
    departure: float = 10.0
    alpha_margin: float = math.radians(2.0)
    excess: float = 0.0
    excess_limits: tuple | None = eqx.field(static=True, default=None)

    def __check_init__(self):
        if self.excess_limits is not None:
            lo, hi = (tuple(float(v) for v in b) for b in self.excess_limits)
            if len(lo) != 2 or len(hi) != 2 or not all(a < b for a, b in zip(lo, hi)):
                raise ValueError(
                    "CostWeights: excess_limits must be ((Phi_min, delta_e_min), (Phi_max, "
                    f"delta_e_max)) with each minimum below its maximum; got {self.excess_limits}."
                )
        if not self.excess >= 0:
            raise ValueError(f"CostWeights: excess must be >= 0, got {self.excess}.")


def _default_weights(scenario) -> CostWeights:
    if scenario.name == "parker_climb":
        return CostWeights(tracked={"V": 10.0, "gamma": math.radians(0.1)})
    return CostWeights()


def _masked(valid, a):
    """Samples after the end of a run replaced by the first sample (finite, zero gradient)."""
    v = valid.reshape((-1,) + (1,) * (a.ndim - 1))
    return jnp.where(v, a, a[0])


def _time_mean(ts, a):
    """Time average by the trapezoid rule over the save grid."""
    dt = jnp.diff(ts)
    mid = 0.5 * (a[1:] + a[:-1])
    return jnp.sum(mid * dt) / (ts[-1] - ts[0])


class SimulationCost(eqx.Module):
    """Closed-loop simulation cost of a controller on one vehicle and a scenario: tracking + effort +
    saturation + flexible excitation + departure (see :class:`CostWeights`). Simulated with
    ``saturation=hj.SmoothClip()`` by default so that the cost has useful gradients where a command
    saturates (validate with ``hj.HardClip()``). ``rtol``/``atol`` as in :func:`hsvjax.simulate`.
    ``adjoint``: how diffrax differentiates the run (default None: checkpointed reverse mode);
    :func:`hsvjax.tuning.optimize` sets it from its gradient mode (``diffrax.ForwardMode()`` for
    :class:`~hsvjax.tuning.Forward`, a checkpoint count for :class:`~hsvjax.tuning.Reverse`)."""

    scenario: Any
    weights: CostWeights | None = None
    saturation: AbstractSaturation | str = eqx.field(static=True, default=SmoothClip())
    rtol: float = 1e-6
    atol: float = 1e-6
    max_steps: int = eqx.field(static=True, default=20_000)
    adjoint: object = eqx.field(static=True, default=None)

    def simulate(self, ctrl, veh) -> Simulation:
        return simulate(
            veh,
            ctrl,
            self.scenario,
            saturation=self.saturation,
            rtol=self.rtol,
            atol=self.atol,
            max_steps=self.max_steps,
            adjoint=self.adjoint,
        )

    def terms_of(self, res: Simulation, veh: Vehicle) -> dict:
        """The cost terms of a simulated run (each a scalar)."""
        w = _default_weights(self.scenario) if self.weights is None else self.weights
        veh = self.scenario.apply_limits(veh)
        valid = res.valid
        m = lambda a: _masked(valid, a)
        ts = res.ts
        x = jax.tree_util.tree_map(m, res.x)
        ref = res.ref
        outs = dict(
            gamma=(x.theta - x.alpha, ref.gamma),
            mach=(atmosphere.mach(x.h, x.V), ref.mach),
            V=(x.V, ref.V),
            h=(x.h, ref.h),
        )
        fail = w.departure * (1.0 - valid.astype(float))
        track = 0.0
        for name, scale in w.tracked.items():
            y, r = outs[name]
            track = track + jnp.where(valid, ((y - r) / scale) ** 2, 0.0)
        tracking = _time_mean(ts, track)
        u = jax.tree_util.tree_map(m, res.u_cmd)
        de_span = 0.5 * (veh.de_max - veh.de_min)
        de_mid = 0.5 * (veh.de_max + veh.de_min)
        ph_span = 0.5 * (veh.Phi_max - veh.Phi_min)
        ph_mid = 0.5 * (veh.Phi_max + veh.Phi_min)
        effort = w.effort * _time_mean(
            ts,
            jnp.where(
                valid,
                ((u.delta_e - u.delta_e[0]) / de_span) ** 2 + ((u.Phi - u.Phi[0]) / ph_span) ** 2,
                0.0,
            ),
        )
        sat_w = 0.01  # transition width as a share of the half range
        over = jax.nn.sigmoid(
            (jnp.abs(u.delta_e - de_mid) / de_span - 1.0) / sat_w
        ) + jax.nn.sigmoid((jnp.abs(u.Phi - ph_mid) / ph_span - 1.0) / sat_w)
        saturation = w.saturation * _time_mean(ts, jnp.where(valid, over, 0.0))
        if w.excess_limits is None:
            lo_ph, lo_de, hi_ph, hi_de = veh.Phi_min, veh.de_min, veh.Phi_max, veh.de_max
        else:
            (lo_ph, lo_de), (hi_ph, hi_de) = w.excess_limits
        sq = lambda u, lo, hi: (
            (jax.nn.relu(u - hi) ** 2 + jax.nn.relu(lo - u) ** 2) / (0.5 * (hi - lo)) ** 2
        )
        ex = sq(u.Phi, lo_ph, hi_ph) + sq(u.delta_e, lo_de, hi_de)
        excess = w.excess * _time_mean(ts, jnp.where(valid, ex, 0.0))
        d_eta = (x.eta - x.eta[0]) / w.flex_scale
        flex = w.flex * _time_mean(ts, jnp.where(valid, jnp.sum(d_eta**2, axis=-1), 0.0))
        a_lo, a_hi = veh.alpha_min + w.alpha_margin, veh.alpha_max - w.alpha_margin
        barrier = _softplus(x.alpha - a_hi, 0.2 * w.alpha_margin) + _softplus(
            a_lo - x.alpha, 0.2 * w.alpha_margin
        )
        # the barrier, and the share of the run lost to a departure (counted twice: beside the
        # barrier's 1 after the end, the share itself)
        departure = w.departure * _time_mean(ts, jnp.where(valid, barrier / w.alpha_margin, 1.0))
        departure = departure + _time_mean(ts, fail)
        return dict(
            tracking=tracking,
            effort=effort,
            saturation=saturation,
            excess=excess,
            flex=flex,
            departure=departure,
        )

    def terms(self, ctrl, veh) -> dict:
        return self.terms_of(self.simulate(ctrl, veh), veh)

    def __call__(self, ctrl, veh):
        t = self.terms(ctrl, veh)
        total = sum(t.values())
        # a run whose trim failed or that produced no finite cost counts as a full departure
        w = _default_weights(self.scenario) if self.weights is None else self.weights
        return jnp.where(jnp.isfinite(total), total, 2.0 * w.departure)


class Nominal(eqx.Module):
    """A per-vehicle cost on one vehicle: ``objective(ctrl, key) = cost(ctrl, veh)``."""

    cost: eqx.Module
    veh: Vehicle

    def __call__(self, ctrl, key=None):
        return self.cost(ctrl, self.veh)

    def terms(self, ctrl):
        return self.cost.terms(ctrl, self.veh)

    def report(self, ctrl):
        return self.cost.report(ctrl, self.veh)


# Ensembles up to this many members are simulated one member at a time by default (Ensemble).
SEQUENTIAL_UP_TO = 8


class Ensemble(eqx.Module):
    """A per-vehicle cost over an ensemble, aggregated by a risk measure (default
    :class:`~hsvjax.tuning.Mean`; e.g. ``CVaR(0.8)``): over a fixed batch ``vehicles`` (leading
    axis on every leaf), or over ``n`` vehicles drawn by ``sampler(key, n)`` afresh for every key
    (for ``resample=True`` in :func:`hsvjax.tuning.optimize`).

    ``batch_size``: members simulated together in one vmapped batch; the batches run one after
    another (``jax.lax.map``). Default: one member at a time for ensembles of up to
    :data:`SEQUENTIAL_UP_TO` members, else all together. Under :func:`hsvjax.prefer_native_loops`
    one member's solver loop compiles to a single native function, which a vmapped loop cannot
    when its members save their outputs at different steps (a scatter), so a few members run
    faster one at a time (and their gradient too), while from about :data:`SEQUENTIAL_UP_TO`
    members the two are even; without native loops a few members one at a time are about as fast
    as vmapped and compile faster (``benchmarks/README.md``, "Measurements behind the library's
    defaults"). The costs are the same either way."""

    cost: eqx.Module
    vehicles: Vehicle | None
    risk: AbstractRisk
    sampler: Callable | None = eqx.field(static=True)
    n: int = eqx.field(static=True)
    batch_size: int | None = eqx.field(static=True)

    def __init__(
        self,
        cost,
        vehicles=None,
        *,
        risk: AbstractRisk | None = None,
        sampler=None,
        n: int = 0,
        batch_size: int | None = None,
    ):
        if risk is not None and not isinstance(risk, AbstractRisk):
            raise TypeError(
                f"risk must be a risk measure such as hj.tuning.Mean() or hj.tuning.CVaR(0.9), "
                f"got {risk!r}."
            )
        self.cost, self.vehicles, self.sampler, self.n = cost, vehicles, sampler, n
        self.risk = Mean() if risk is None else risk
        self.batch_size = batch_size

    def __check_init__(self):
        if (self.vehicles is None) == (self.sampler is None):
            raise ValueError(
                "Ensemble needs either a fixed batch `vehicles` or a `sampler` (with `n`)."
            )
        if self.sampler is not None and self.n < 1:
            raise ValueError("Ensemble with a sampler needs n >= 1 members.")
        if self.batch_size is not None and (
            isinstance(self.batch_size, bool)
            or not isinstance(self.batch_size, int)
            or self.batch_size < 1
        ):
            raise ValueError(
                f"Ensemble: batch_size must be a positive number of members or None, got "
                f"{self.batch_size!r}."
            )

    def members(self, key=None):
        """The vehicles (drawn from ``key`` for a resampling ensemble)."""
        if self.sampler is None:
            return self.vehicles
        if key is None:
            raise ValueError("this ensemble resamples its vehicles: pass a key.")
        return self.sampler(key, self.n)

    def costs(self, ctrl, key=None):
        """Per-member costs."""
        members = self.members(key)
        n = jax.tree_util.tree_leaves(members)[0].shape[0]
        size = self.batch_size
        if size is None:
            size = 1 if n <= SEQUENTIAL_UP_TO else n
        one = lambda v: self.cost(ctrl, v)
        if size >= n:
            return jax.vmap(one)(members)
        return jax.lax.map(one, members, batch_size=size)

    def __call__(self, ctrl, key=None):
        return self.risk(self.costs(ctrl, key))
