"""Tuning goals in the spirit of MATLAB's systune: soft goals (minimised) and hard goals
(constraints), solved by an augmented Lagrangian around :func:`hsvjax.tuning.optimize`.

A *goal* measures one quantity of a controller on one vehicle (``measure(ctrl, veh, smooth)``:
a disk margin, a phase margin, a flexible-mode damping ratio, an overshoot, a settling time, a
peak elevator excursion, a tracking cost) and compares it with a bound. Its *violation* is the
normalised excess ``(value - bound) / scale`` for an upper bound (``AtMost``-type goals:
overshoot, settling time, peak elevator) and ``(bound - value) / scale`` for a lower bound
(margins, damping); a goal holds when the violation is ``<= 0``. Over an ensemble of vehicles
(``vehicles`` with a leading batch axis) the per-vehicle violations are aggregated by a risk
object of :mod:`hsvjax.tuning.risk`: ``Mean()``, ``CVaR(beta)`` (the mean of the worst
``1 - beta`` share) or ``WorstCase()``. Loop goals evaluate the loop transfer (:func:`hsvjax.loop_transfer`) of every
member in one vmapped call; simulation goals fly the scenario (:func:`hsvjax.simulate`).

:func:`tune` minimises the sum of the soft goals' violations subject to every hard goal's
violation ``<= 0`` with the augmented Lagrangian of Nocedal & Wright (2006, §17.4) for
inequalities, ``psi(c) = lambda c + mu c^2 / 2`` where ``c > -lambda / mu``, else
``-lambda^2 / (2 mu)``: each outer iteration runs the existing optimiser on the free gains, then
updates ``lambda <- max(0, lambda + mu c)`` and raises ``mu`` when the violation did not shrink
enough. During the optimisation the smooth versions of the measures are used; the report
(:class:`GoalResult`) evaluates the exact ones and says which hard goals hold.
"""

import abc
import math
from collections.abc import Callable
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._dynamics import AbstractSaturation, SmoothClip
from .._loops import feedback, loop_transfer
from .._margins import (
    _one_after_another,
    loop_disk_margins,
    loop_margins,
    smooth_disk_margin,
    smooth_min,
)
from .._modes import flexible_mode_damping
from .._step_info import smooth_step_info, step_info, step_output
from .objectives import SimulationCost
from .risk import AbstractRisk, Mean

__all__ = [
    "AtLeast",
    "AtMost",
    "DiskMarginGoal",
    "ElevatorPeakGoal",
    "FlexibleDampingGoal",
    "Goal",
    "Minimize",
    "OvershootGoal",
    "PhaseMarginGoal",
    "SettlingTimeGoal",
    "TrackingGoal",
]


# --------------------------------------------------------------------------- goals


def _is_batched(vehicles):
    return vehicles is not None and jnp.ndim(vehicles.m) >= 1


class Goal(eqx.Module):
    """A tuning goal (see the module docstring), abstract. A final goal class supplies
    :meth:`measure`, the ``bound`` (a field or a property naming it in the goal's own words), the
    ``scale``, the ``vehicles`` and the ``risk``, and says with the class variable ``upper``
    whether the bound is an upper (``value <= bound``) or a lower one."""

    vehicles: eqx.AbstractVar[object]
    risk: eqx.AbstractVar[AbstractRisk]
    scale: eqx.AbstractVar[float]
    bound: eqx.AbstractVar[float]
    upper: eqx.AbstractClassVar[bool]

    @abc.abstractmethod
    def measure(self, ctrl, veh, smooth: bool):
        """The goal's quantity for ``ctrl`` on one vehicle (natural units)."""

    def _bound_scale(self):
        return self.bound, self.scale

    def _normalise(self, m):
        b, s = self._bound_scale()
        v = (m - b) / s if self.upper else (b - m) / s
        # a non-finite measure (failed trim or run) counts as a violation of 10 scales
        return jnp.where(jnp.isfinite(v), v, 10.0)

    def violations(self, ctrl, smooth: bool = True):
        """Per-vehicle violations (a scalar for one vehicle)."""
        veh = self.vehicles
        if _is_batched(veh):
            return jax.vmap(lambda v: self._normalise(self.measure(ctrl, v, smooth)))(veh)
        return self._normalise(self.measure(ctrl, veh, smooth))

    def violation(self, ctrl, key=None, smooth: bool = True):
        """The aggregated violation (``<= 0``: the goal holds)."""
        v = self.violations(ctrl, smooth)
        return self.risk(v) if jnp.ndim(v) else v

    def value(self, ctrl, smooth: bool = False):
        """The aggregated quantity in natural units (the bound moved by the violation)."""
        b, s = self._bound_scale()
        v = self.violation(ctrl, smooth=smooth)
        return b + s * v if self.upper else b - s * v

    def describe(self) -> str:
        b, _ = self._bound_scale()
        return f"{type(self).__name__} {'<=' if self.upper else '>='} {float(np.asarray(b)):g}"


class _LoopGoal(Goal):
    """Common fields of the loop goals: ``scenario`` (plant set-up, trim), ``vehicles`` (one or
    a batch), ``omega`` (frequency grid, rad/s), ``at`` (``"input"``/``"output"``), ``loop``
    (optional ``loop(ctrl, veh) -> square loop``, replacing :func:`hsvjax.loop_transfer`),
    ``channels`` (loop indices; default all, loop at a time, the worst counts). They are
    keyword-only, after each goal's own bound."""

    scenario: object = eqx.field(default=None, kw_only=True)
    vehicles: object = eqx.field(default=None, kw_only=True)
    omega: jax.Array = eqx.field(default=None, kw_only=True)
    risk: AbstractRisk = eqx.field(default=Mean(), kw_only=True)
    at: str = eqx.field(static=True, default="input", kw_only=True)
    loop: Callable | None = eqx.field(static=True, default=None, kw_only=True)
    channels: tuple | None = eqx.field(static=True, default=None, kw_only=True)

    def __check_init__(self):
        if self.loop is None and (self.scenario is None or self.vehicles is None):
            raise ValueError(
                f"{type(self).__name__}: give a scenario and vehicles (one or a "
                "batch), or a loop(ctrl, veh) function."
            )
        if self.omega is None:
            raise ValueError(
                f"{type(self).__name__}: give the frequency grid omega (rad/s), e.g. "
                "hj.default_frequencies(loop, 1000)."
            )

    def _loop(self, ctrl, veh):
        if self.loop is not None:
            return self.loop(ctrl, veh)
        return loop_transfer(veh, ctrl, self.scenario, at=self.at)

    def _channels(self, L):
        m = L.B.shape[-1]
        return tuple(range(m)) if self.channels is None else tuple(self.channels)


class DiskMarginGoal(_LoopGoal):
    """Disk margin ``alpha >= min_margin`` (python-control's ``disk_margins`` with ``skew``),
    loop at a time at the plant input (default), the worst channel. Smooth version:
    :func:`hsvjax.smooth_disk_margin` over the grid and a soft minimum over the channels.
    (``alpha = 0.6`` balanced: about 5.4 dB and 33 deg of simultaneous gain/phase variation.)"""

    min_margin: float
    skew: float = eqx.field(default=0.0, kw_only=True)
    scale: float = eqx.field(default=0.1, kw_only=True)
    temperature: float = eqx.field(default=0.005, kw_only=True)

    upper: ClassVar[bool] = False

    @property
    def bound(self):
        return self.min_margin

    def measure(self, ctrl, veh, smooth):
        L = self._loop(ctrl, veh)
        if smooth:
            vals = _one_after_another(
                lambda Li: smooth_disk_margin(
                    Li, self.omega, skew=self.skew, temperature=self.temperature
                ),
                L,
                self._channels(L),
            )
            return smooth_min(vals, self.temperature)
        vals = loop_disk_margins(L, self.omega, skew=self.skew, channels=self._channels(L))
        return jnp.min(vals.disk_margin)


class PhaseMarginGoal(_LoopGoal):
    """Classical phase margin ``>= min_deg`` (deg), loop at a time, the worst channel (a channel
    without a gain crossover counts as 180 deg). The exact margin is differentiable (implicit
    function at the crossover); the smooth version takes a soft minimum over the channels."""

    min_deg: float
    scale: float = eqx.field(default=10.0, kw_only=True)
    temperature: float = eqx.field(default=1.0, kw_only=True)

    upper: ClassVar[bool] = False

    @property
    def bound(self):
        return self.min_deg

    def measure(self, ctrl, veh, smooth):
        L = self._loop(ctrl, veh)
        pm = loop_margins(L, self.omega, channels=self._channels(L)).phase_margin
        vals = jnp.where(jnp.isfinite(pm), pm, 180.0)
        return smooth_min(vals, self.temperature) if smooth else jnp.min(vals)


class FlexibleDampingGoal(_LoopGoal):
    """Damping ratio of every closed-loop flexible mode ``>= min_zeta``
    (:func:`hsvjax.flexible_mode_damping` of the closed loop :func:`hsvjax.feedback`); the
    smooth version takes a soft minimum over the modes."""

    min_zeta: float
    scale: float = eqx.field(default=0.01, kw_only=True)
    temperature: float = eqx.field(default=0.0005, kw_only=True)

    upper: ClassVar[bool] = False

    @property
    def bound(self):
        return self.min_zeta

    def measure(self, ctrl, veh, smooth):
        zeta = flexible_mode_damping(feedback(self._loop(ctrl, veh))).zeta
        return smooth_min(zeta, self.temperature) if smooth else jnp.min(zeta)


class _SimGoal(Goal):
    """Common part of the simulation goals: ``scenario`` flown with ``saturation`` (default
    ``hj.SmoothClip()``) and the solver settings, on ``vehicles`` aggregated by ``risk`` (keyword-only)."""

    scenario: object = eqx.field(default=None, kw_only=True)
    vehicles: object = eqx.field(default=None, kw_only=True)
    risk: AbstractRisk = eqx.field(default=Mean(), kw_only=True)
    saturation: AbstractSaturation | str = eqx.field(
        static=True, default=SmoothClip(), kw_only=True
    )
    rtol: float = eqx.field(default=1e-6, kw_only=True)
    atol: float = eqx.field(default=1e-6, kw_only=True)
    max_steps: int = eqx.field(static=True, default=20_000, kw_only=True)

    def _cost(self, weights=None) -> SimulationCost:
        """The scenario and solver settings as a :class:`SimulationCost` (its run and terms)."""
        return SimulationCost(
            self.scenario,
            weights,
            saturation=self.saturation,
            rtol=self.rtol,
            atol=self.atol,
            max_steps=self.max_steps,
        )

    def _sim(self, ctrl, veh):
        return self._cost().simulate(ctrl, veh)


def _output(sim, name):
    return step_output(sim, name, relative=False)


class _StepGoal(_SimGoal):
    """A simulation goal on a step response: ``output`` (default gamma) and the commanded change
    ``yfinal`` (default the reference's last value minus the initial output), keyword-only."""

    output: str = eqx.field(static=True, default="gamma", kw_only=True)
    yfinal: float | None = eqx.field(default=None, kw_only=True)

    def _yfinal(self, sim):
        if self.yfinal is not None:
            return jnp.asarray(self.yfinal, dtype=float)
        ref = {"gamma": sim.ref.gamma, "V": sim.ref.V, "h": sim.ref.h, "Mach": sim.ref.mach}
        if self.output not in ref:
            raise ValueError(
                f"{type(self).__name__}: give yfinal for output {self.output!r} "
                "(only gamma, V, h and Mach have a reference)."
            )
        r = ref[self.output]
        _, y = _output(sim, self.output)
        return r[-1] - y[0]


class OvershootGoal(_StepGoal):
    """Overshoot of ``output`` (default gamma) in ``scenario`` ``<= max_percent`` (%), relative
    to the commanded change (``yfinal``: default the reference's last value minus the initial
    output). Smooth version: :func:`hsvjax.smooth_step_info`."""

    max_percent: float
    scale: float = eqx.field(default=5.0, kw_only=True)
    width: float = eqx.field(default=0.01, kw_only=True)

    upper: ClassVar[bool] = True

    @property
    def bound(self):
        return self.max_percent

    def measure(self, ctrl, veh, smooth):
        sim = self._sim(ctrl, veh)
        yf = self._yfinal(sim)
        if smooth:
            return smooth_step_info(sim, output=self.output, yfinal=yf, width=self.width).overshoot
        return step_info(sim, output=self.output, yfinal=yf).Overshoot


class SettlingTimeGoal(_StepGoal):
    """Settling time of ``output`` into ``threshold`` (2 %) of the commanded change
    ``<= max_time`` (s). Smooth version: :func:`hsvjax.smooth_step_info`."""

    max_time: float
    threshold: float = eqx.field(default=0.02, kw_only=True)
    scale: float = eqx.field(default=1.0, kw_only=True)
    width: float = eqx.field(default=0.01, kw_only=True)

    upper: ClassVar[bool] = True

    @property
    def bound(self):
        return self.max_time

    def measure(self, ctrl, veh, smooth):
        sim = self._sim(ctrl, veh)
        yf = self._yfinal(sim)
        if smooth:
            return smooth_step_info(
                sim,
                output=self.output,
                yfinal=yf,
                width=self.width,
                SettlingTimeThreshold=self.threshold,
            ).settling_time
        t = step_info(
            sim, output=self.output, yfinal=yf, SettlingTimeThreshold=self.threshold
        ).SettlingTime
        return jnp.where(jnp.isnan(t), sim.ts[-1] + 1.0, t)  # never settled: past the run


class ElevatorPeakGoal(_SimGoal):
    """Peak elevator excursion from trim ``max |delta_e(t) - delta_e(0)| <= limit`` (rad) over
    the scenario (the commanded elevator, before saturation). Smooth version: a log-sum-exp
    maximum with ``width`` (rad)."""

    limit: float
    scale: float = eqx.field(default=math.radians(1.0), kw_only=True)
    width: float = eqx.field(default=math.radians(0.05), kw_only=True)

    upper: ClassVar[bool] = True

    @property
    def bound(self):
        return self.limit

    def measure(self, ctrl, veh, smooth):
        sim = self._sim(ctrl, veh)
        de = sim.u_cmd.delta_e
        de = jnp.where(sim.valid, de, de[0])
        d = de - de[0]
        if smooth:
            a = jnp.sqrt(d**2 + (0.1 * self.width) ** 2)
            return self.width * jax.scipy.special.logsumexp(a / self.width)
        return jnp.max(jnp.abs(d))


class TrackingGoal(_SimGoal):
    """A tracking cost to minimise (soft goal) or bound by ``max_cost``: the terms ``terms`` of
    :class:`hsvjax.tuning.SimulationCost` (default all: tracking, effort, saturation, flex,
    departure) for ``scenario`` with ``weights``."""

    weights: object = eqx.field(default=None, kw_only=True)
    terms: tuple | None = eqx.field(static=True, default=None, kw_only=True)
    max_cost: float = eqx.field(default=0.0, kw_only=True)
    scale: float = eqx.field(default=1.0, kw_only=True)

    upper: ClassVar[bool] = True

    @property
    def bound(self):
        return self.max_cost

    def measure(self, ctrl, veh, smooth):
        t = self._cost(self.weights).terms(ctrl, veh)
        keys = tuple(t) if self.terms is None else self.terms
        return sum(t[k] for k in keys)


class _UserGoal(Goal):
    """A goal on a user's function ``fn(ctrl, veh)`` (pure and differentiable; ``smooth_fn``, when
    given, is used during the optimisation): :class:`AtMost`, :class:`AtLeast`, :class:`Minimize`."""

    fn: eqx.AbstractVar[Callable]
    smooth_fn: eqx.AbstractVar[Callable | None]

    def measure(self, ctrl, veh, smooth):
        f = self.smooth_fn if (smooth and self.smooth_fn is not None) else self.fn
        return f(ctrl, veh)


class AtMost(_UserGoal):
    """A user goal ``fn(ctrl, veh) <= bound``."""

    fn: Callable = eqx.field(static=True)
    bound: float = 0.0
    vehicles: object = None
    risk: AbstractRisk = Mean()
    scale: float = 1.0
    smooth_fn: Callable | None = eqx.field(static=True, default=None)
    upper: ClassVar[bool] = True


class AtLeast(_UserGoal):
    """A user goal ``fn(ctrl, veh) >= bound``."""

    fn: Callable = eqx.field(static=True)
    bound: float = 0.0
    vehicles: object = None
    risk: AbstractRisk = Mean()
    scale: float = 1.0
    smooth_fn: Callable | None = eqx.field(static=True, default=None)
    upper: ClassVar[bool] = False


class Minimize(_UserGoal):
    """A soft goal that minimises ``fn(ctrl, veh) / scale`` over ``vehicles`` aggregated by
    ``risk`` (a goal ``fn <= 0``; as a hard goal it asks for ``fn <= 0``)."""

    fn: Callable = eqx.field(static=True)
    vehicles: object = eqx.field(default=None, kw_only=True)
    risk: AbstractRisk = eqx.field(default=Mean(), kw_only=True)
    scale: float = eqx.field(default=1.0, kw_only=True)
    smooth_fn: Callable | None = eqx.field(static=True, default=None, kw_only=True)
    bound: ClassVar[float] = 0.0
    upper: ClassVar[bool] = True
