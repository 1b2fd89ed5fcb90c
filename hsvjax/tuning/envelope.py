"""Tuning a gain schedule through the nonlinear runs it must fly, and validating it there.

The envelope's manoeuvres as scenarios, the objective that flies them, and the validation table:

* :func:`gamma_step`, :func:`speed_step` -- a 0.5 deg flight-path-angle step at constant Mach and a
  prefiltered 100 ft/s speed step, from trimmed level flight at a (Mach, q-bar) point, within the
  operating limits :data:`OPERATING_LIMITS` (fuel ratio within [0.1, 1.1], elevator within
  +-20 deg); :func:`envelope_runs` -- Parker et al. 2007's climb plus both steps at Mach 8, 9 and
  10 (q-bar 1800, 1500, 1300 psf), the runs a schedule over that envelope must fly;
* :class:`EnvelopeObjective` / :func:`envelope_objective` -- every run simulated on every vehicle
  of a training ensemble (:class:`~hsvjax.tuning.SimulationCost`, smooth saturation for the
  gradients) in one compiled call, each run's tracking error normalised by a scale of its own
  (so that the climb, whose errors are small, counts as much as a speed step), plus a penalty on
  commands beyond the operating limits and the departure barrier;
* :func:`validate` -- the same runs on held-out vehicles with hard saturation (the plant the user
  flies): departures and the normalised RMS tracking error per run
  (:class:`EnvelopeValidation`).

The normalised RMS error of a run is ``sqrt(rms(e_V / 10 ft/s)^2 + rms(e_gamma / 1 deg)^2)``
over the samples of the vehicles that fly, the metric of the tables in the docs. In training, the
tracking term of run ``r`` is the time-mean of the same squared normalised errors divided by
``scale_r^2`` (``scale_r``: the run's normalised RMS error under the starting gains, by default);
a gain set at ``1`` tracks like the start, and ``0.64`` is 0.8 times its RMS error.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import references, scenarios
from .._dynamics import AbstractSaturation, HardClip, SmoothClip
from .._simulate import simulate_ensemble
from .._trim import FlightCondition, trim
from .._vehicle import Vehicle
from .objectives import CostWeights, Ensemble, SimulationCost
from .risk import AbstractRisk, Mean

__all__ = [
    "OPERATING_LIMITS",
    "ENVELOPE_POINTS",
    "gamma_step",
    "speed_step",
    "envelope_runs",
    "EnvelopeObjective",
    "envelope_objective",
    "EnvelopeValidation",
    "validate",
    "normalised_rms",
    "DESIGN_POINTS",
    "LINEAR_EVAL_POINTS",
    "default_schedule",
    "linear_warm_start_objective",
    "run_limits",
    "run_scales",
    "with_run_limits",
]

#: ``((Phi_min, delta_e_min), (Phi_max, delta_e_max))``: the operating limits of the envelope runs
#: (the robustness thesis' limits: fuel ratio within [0.1, 1.1], elevator within +-20 deg).
OPERATING_LIMITS = ((0.1, math.radians(-20.0)), (1.1, math.radians(20.0)))

#: (Mach, q-bar in psf) of the envelope's step manoeuvres.
ENVELOPE_POINTS = ((8.0, 1800.0), (9.0, 1500.0), (10.0, 1300.0))

#: The validation metric's error scales: 10 ft/s of speed and 1 deg of flight-path angle count 1.
ERROR_SCALES = {"V": 10.0, "gamma": math.radians(1.0)}


def _limits(limits):
    (phi_lo, de_lo), (phi_hi, de_hi) = limits
    return (
        ("de_min", float(de_lo)),
        ("de_max", float(de_hi)),
        ("Phi_min", float(phi_lo)),
        ("Phi_max", float(phi_hi)),
    )


def _step_scenario(name, veh, mach, qbar, reference, duration, limits):
    if not (math.isfinite(duration) and duration > 0):
        raise ValueError(f"{name}: duration must be a positive number of seconds, got {duration}.")
    return scenarios.Scenario(
        name=name,
        preset="parker2007",
        condition=FlightCondition(mach=mach, qbar=qbar),
        reference=reference,
        duration=float(duration),
        limits=_limits(limits),
        n_save=int(round(duration * 10)) + 1,
        max_step=0.05,
    )


def gamma_step(
    veh: Vehicle,
    mach: float,
    qbar: float,
    *,
    step: float = math.radians(0.5),
    duration: float = 20.0,
    limits=OPERATING_LIMITS,
) -> scenarios.Scenario:
    """A flight-path-angle step of ``step`` rad at constant Mach from trimmed level flight of
    ``veh`` at ``mach`` and ``qbar`` (psf), ``duration`` s, saved every 0.1 s, within ``limits``
    (:data:`OPERATING_LIMITS`)."""
    tp = trim(veh, FlightCondition(mach=mach, qbar=qbar))
    ref = references.ConstantMachGamma(
        mach=jnp.asarray(mach, dtype=float),
        gamma0=jnp.asarray(0.0),
        gamma1=jnp.asarray(step, dtype=float),
        t_step=jnp.asarray(0.0),
        width=jnp.asarray(0.0),
        h0=tp.x.h,
        V0=tp.x.V,
    )
    return _step_scenario("envelope_gamma_step", veh, mach, qbar, ref, duration, limits)


def speed_step(
    veh: Vehicle,
    mach: float,
    qbar: float,
    *,
    step: float = 100.0,
    omega: float = 0.5,
    zeta: float = 0.9,
    duration: float = 30.0,
    limits=OPERATING_LIMITS,
) -> scenarios.Scenario:
    """A speed step of ``step`` ft/s through a second-order prefilter (``omega`` rad/s, ``zeta``)
    at constant altitude, from trimmed level flight of ``veh`` at ``mach`` and ``qbar`` (psf),
    ``duration`` s, saved every 0.1 s, within ``limits`` (:data:`OPERATING_LIMITS`)."""
    tp = trim(veh, FlightCondition(mach=mach, qbar=qbar))
    ref = references.PrefilteredSteps(
        h0=tp.x.h,
        V0=tp.x.V,
        h_steps=(0.0,),
        h_times=(0.0,),
        V_steps=(float(step),),
        V_times=(0.0,),
        omega=omega,
        zeta=zeta,
    )
    return _step_scenario("envelope_speed_step", veh, mach, qbar, ref, duration, limits)


def envelope_runs(
    veh: Vehicle,
    *,
    points=ENVELOPE_POINTS,
    climb_duration: float = 400.0,
    gamma_duration: float = 20.0,
    speed_duration: float = 30.0,
) -> dict:
    """``{name: Scenario}``: Parker et al. 2007's climb (``climb_duration`` s, saved every second;
    the vehicle's own limits), then a :func:`gamma_step` and a :func:`speed_step` at each (Mach,
    q-bar) of ``points``. Names: ``"climb"``, ``"gamma M8 q1800"``, ``"V M8 q1800"``, ..."""
    runs = {}
    if climb_duration:
        n = int(round(climb_duration)) + 1
        runs["climb"] = scenarios.parker_climb(veh).with_duration(climb_duration, n_save=n)
    for m, q in points:
        runs[f"gamma M{m:g} q{q:g}"] = gamma_step(veh, m, q, duration=gamma_duration)
    for m, q in points:
        runs[f"V M{m:g} q{q:g}"] = speed_step(veh, m, q, duration=speed_duration)
    return runs


#: (Mach, q-bar in psf) of the default schedule's six design points.
DESIGN_POINTS = tuple((m, q) for m in (8.0, 9.0, 10.0) for q in (1000.0, 2000.0))

#: (Mach, q-bar) of the linear warm start's evaluation points: between and beyond the design points.
LINEAR_EVAL_POINTS = tuple((m, q) for m in (7.9, 9.0, 10.2) for q in (950.0, 1500.0, 2050.0))


def default_schedule(veh: Vehicle, *, points=DESIGN_POINTS, anti_windup: float | None = 1.0):
    """The envelope's default gain schedule on the design vehicle ``veh``: a
    :class:`~hsvjax.controllers.ScheduledLQI` with Bryson weights at each (Mach, q-bar) of
    ``points`` (default six: Mach 8, 9, 10 at 1000 and 2000 psf), scheduled on normalised (Mach,
    q-bar) (centre Mach 9 and 1500 psf, scales 1 and 500 psf) with a normalised Gaussian radial
    basis of width 0.5, the tracked states about the reference (``operating_point="reference"``)
    and, unless ``anti_windup`` is None, back-calculation anti-windup at that rate (1/s) with the
    :data:`OPERATING_LIMITS`."""
    from ..controllers.scheduled import MachQbar, NormalizedRBF, ScheduledLQI

    ctrl = ScheduledLQI.design(
        veh,
        [FlightCondition(mach=m, qbar=q) for m, q in points],
        scheduling=MachQbar(centre=(9.0, 1500.0), scale=(1.0, 500.0)),
        interpolation=NormalizedRBF(width=0.5),
        operating_point="reference",
    )
    if anti_windup is None:
        return ctrl
    lo, hi = OPERATING_LIMITS
    return ctrl.with_anti_windup(anti_windup, lo, hi)


def linear_warm_start_objective(ctrl, vehicles: Vehicle, *, points=LINEAR_EVAL_POINTS):
    """The cheap first stage of a multi-fidelity tuning: :func:`hsvjax.tuning.linear_envelope_objective`
    at the (Mach, q-bar) ``points`` on ``vehicles``, with the actuator-limit term of a 100 ft/s
    speed step (through the runs' 0.5 rad/s, 0.9 prefilter) and a 0.5 deg flight-path step against
    the :data:`OPERATING_LIMITS` shrunk by 0.05 and 1 deg (:class:`~hsvjax.tuning.CommandLimits`,
    weight 10). Linear algebra only; it does not model the anti-windup."""
    from .schedules import CommandLimits, linear_envelope_objective

    (phi_lo, de_lo), (phi_hi, de_hi) = OPERATING_LIMITS
    limits = CommandLimits(
        steps=(100.0, math.radians(0.5)),
        omega=(0.5, 0.0),
        zeta=(0.9, 0.0),
        lower=(phi_lo, de_lo),
        upper=(phi_hi, de_hi),
        margin=(0.05, math.radians(1.0)),
        weight=10.0,
    )
    conds = [FlightCondition(mach=m, qbar=q) for m, q in points]
    return linear_envelope_objective(ctrl, vehicles, conds, limits=limits)


def run_limits(scenario, veh: Vehicle):
    """``(lower, upper)`` (2,) each: the fuel-ratio and elevator limits of the plant ``veh`` in
    ``scenario`` (its own limits, or the scenario's where it sets them)."""
    v = scenario.apply_limits(veh)
    first = lambda a: jnp.ravel(jnp.asarray(a, dtype=float))[0]
    return (
        jnp.stack([first(v.Phi_min), first(v.de_min)]),
        jnp.stack([first(v.Phi_max), first(v.de_max)]),
    )


def with_run_limits(ctrl, limits):
    """``ctrl`` with the limits of its anti-windup (if it has one) set to ``limits`` (``(lower,
    upper)`` of (Phi, delta_e), :func:`run_limits`), in the order of its commands. A flight
    controller knows its actuators' limits: :class:`EnvelopeObjective` and :func:`validate` fly
    each run with the anti-windup at that run's limits."""
    aw = getattr(ctrl, "anti_windup", None)
    if aw is None:
        return ctrl
    lo, hi = limits
    idx = {"Phi": 0, "delta_e": 1}
    names = [n[:-2] if n.endswith("_c") else n for n in ctrl.base.input_names]
    if any(n not in idx for n in names):
        raise ValueError(
            f"with_run_limits: anti-windup limits are known for Phi and delta_e; this controller "
            f"commands {ctrl.base.input_names}."
        )
    sel = np.array([idx[n] for n in names])
    return eqx.tree_at(
        lambda c: (c.anti_windup.lower, c.anti_windup.upper), ctrl, (lo[sel], hi[sel])
    )


class _RunCost(eqx.Module):
    """The per-vehicle cost of one envelope run: the simulation's tracking term over
    ``scale ** 2`` plus its other terms."""

    sim: eqx.Module
    scale: jax.Array

    def __call__(self, ctrl, veh):
        if not isinstance(self.sim, SimulationCost):  # a stand-in (tu.checkpoints_for's step count)
            return self.sim(ctrl, veh)
        t = self.sim.terms(ctrl, veh)
        total = t["tracking"] / self.scale**2 + sum(v for k, v in t.items() if k != "tracking")
        w = self.sim.weights
        return jnp.where(jnp.isfinite(total), total, 2.0 * w.departure)

    def terms(self, ctrl, veh):
        t = dict(self.sim.terms(ctrl, veh))
        t["tracking"] = t["tracking"] / self.scale**2
        return t


def _with_run(ens, scenario, scale):
    """The ensemble ``ens`` of a :class:`_RunCost` with another scenario and scale."""
    is_cost = lambda x: isinstance(x, SimulationCost)
    ens = jax.tree_util.tree_map(
        lambda x: dataclasses.replace(x, scenario=scenario) if is_cost(x) else x,
        ens,
        is_leaf=is_cost,
    )
    return eqx.tree_at(lambda e: e.cost.scale, ens, scale)


class EnvelopeObjective(eqx.Module):
    """Several runs, each over the same ensemble of vehicles: ``objective(ctrl, key) =
    over_runs([cost_r(ctrl_r) for r in runs])`` in one compiled call (module notes), with
    ``cost_r`` the risk over the vehicles of run ``r``'s cost and ``ctrl_r`` the controller with its
    anti-windup at run ``r``'s actuator limits (:func:`with_run_limits`). Runs that differ only in
    numbers (the flight condition, the reference's values, the scale: e.g. the same step at three
    Mach numbers) are simulated together, vmapped, as one solver loop, which compiles once.

    Fields: ``groups`` one :class:`~hsvjax.tuning.Ensemble` per group of alike runs (its
    :class:`~hsvjax.tuning.SimulationCost` holds the group's first scenario); ``scenarios`` each
    group's scenarios stacked (leading axis); ``scales`` (G,), ``lower`` / ``upper`` (G, 2) of each
    group; ``index`` the runs' positions in the group order; ``names`` the runs' names. Build with
    :func:`envelope_objective`."""

    groups: tuple
    scenarios: tuple
    scales: tuple
    lower: tuple
    upper: tuple
    index: tuple = eqx.field(static=True)
    names: tuple = eqx.field(static=True)
    over_runs: AbstractRisk = Mean()

    def __check_init__(self):
        if len(self.index) != len(self.names) or not self.names:
            raise ValueError(
                f"EnvelopeObjective: {len(self.index)} runs and {len(self.names)} names; give one "
                "name per run and at least one run."
            )

    def _each(self, fn):
        """``fn(ensemble, ctrl_limits)`` over every run, vmapped within each group; results in
        the runs' order (concatenated along the leading axis)."""
        outs = []
        for ens, sc, s, lo, hi in zip(
            self.groups, self.scenarios, self.scales, self.lower, self.upper
        ):
            outs.append(
                jax.vmap(lambda a, b, c, d: fn(_with_run(ens, a, b), (c, d)))(sc, s, lo, hi)
            )
        flat = jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs), *outs)
        order = np.argsort(np.asarray(self.index))
        return jax.tree_util.tree_map(lambda a: a[order], flat)

    def per_run(self, ctrl, key=None):
        """Each run's cost (risk over the vehicles), (R,), in the order of ``names``."""
        return self._each(lambda e, lim: e(with_run_limits(ctrl, lim), key))

    def __call__(self, ctrl, key=None):
        return self.over_runs(self.per_run(ctrl, key))

    def terms(self, ctrl, key=None) -> dict:
        """``{run name: {term: mean over the vehicles}}`` (the parts of each run's cost, the
        tracking term divided by the run's scale squared)."""

        def one(e, lim):
            c = with_run_limits(ctrl, lim)
            t = jax.vmap(lambda v: e.cost.terms(c, v))(e.members(key))
            return {k: jnp.mean(v) for k, v in t.items()}

        t = self._each(one)
        return {n: {k: v[i] for k, v in t.items()} for i, n in enumerate(self.names)}


def envelope_objective(
    runs: dict,
    vehicles: Vehicle,
    *,
    scales=None,
    excess: float = 10.0,
    excess_limits=OPERATING_LIMITS,
    effort: float = 0.01,
    departure: float = 10.0,
    saturation: AbstractSaturation | str = SmoothClip(),
    rtol: float = 1e-6,
    atol: float = 1e-6,
    max_steps: int = 20_000,
    risk: AbstractRisk | None = None,
    over_runs: AbstractRisk | None = None,
    vmap_alike: bool = False,
) -> EnvelopeObjective:
    """The simulation objective over the envelope runs ``runs`` (``{name: Scenario}``, e.g.
    :func:`envelope_runs`) on the training ``vehicles`` (a batch, leading axis).

    Per run and vehicle, a :class:`~hsvjax.tuning.SimulationCost` with: the squared speed and
    flight-path errors normalised by 10 ft/s and 1 deg, divided by the square of the run's
    ``scales[name]`` (default 1; :func:`run_scales` of the starting gains makes each run count
    alike); the squared command excess beyond ``excess_limits`` (weight ``excess``, see
    :class:`~hsvjax.tuning.CostWeights`); command effort (``effort``); the departure barrier and the
    share of a run lost to a departure (``departure``). No time-in-saturation count (the excess
    term replaces it). Simulated with ``saturation`` (``hj.SmoothClip()`` for gradients) to ``max_steps``
    solver steps. ``risk`` aggregates each run over the vehicles, ``over_runs`` the runs (both
    default :class:`~hsvjax.tuning.Mean`). ``vmap_alike``: simulate runs that differ only in
    numbers together, vmapped (one solver loop to compile per kind of run; the members then step
    together), or each on its own (a loop each: more to compile, each as fast as it can be)."""
    if not runs:
        raise ValueError("envelope_objective: give at least one run ({name: Scenario}).")
    scales = {} if scales is None else dict(scales)
    unknown = sorted(set(scales) - set(runs))
    if unknown:
        raise ValueError(
            f"envelope_objective: scales for unknown runs {unknown}; the runs are {list(runs)}."
        )
    w = CostWeights(
        tracked=dict(ERROR_SCALES),
        effort=effort,
        saturation=0.0,
        departure=departure,
        excess=excess,
        excess_limits=excess_limits,
    )
    first = jax.tree_util.tree_map(lambda a: a[0], vehicles)
    groups: dict = {}
    for i, (name, sc) in enumerate(runs.items()):
        s = float(scales.get(name, 1.0))
        if not (math.isfinite(s) and s > 0):
            raise ValueError(f"envelope_objective: scale of run {name!r} must be > 0, got {s}.")
        key = jax.tree_util.tree_structure(sc) if vmap_alike else i
        groups.setdefault(key, []).append((i, sc, s, run_limits(sc, first)))
    ens, scs, ss, los, his, index = [], [], [], [], [], []
    stack = lambda *xs: jnp.stack([jnp.asarray(x) for x in xs])
    for members in groups.values():
        sc0 = members[0][1]
        cost = SimulationCost(
            sc0, weights=w, saturation=saturation, rtol=rtol, atol=atol, max_steps=max_steps
        )
        ens.append(Ensemble(_RunCost(cost, jnp.asarray(1.0)), vehicles, risk=risk))
        scs.append(jax.tree_util.tree_map(stack, *[m[1] for m in members]))
        ss.append(jnp.asarray([m[2] for m in members]))
        los.append(jnp.stack([m[3][0] for m in members]))
        his.append(jnp.stack([m[3][1] for m in members]))
        index.extend(m[0] for m in members)
    return EnvelopeObjective(
        groups=tuple(ens),
        scenarios=tuple(scs),
        scales=tuple(ss),
        lower=tuple(los),
        upper=tuple(his),
        index=tuple(index),
        names=tuple(runs),
        over_runs=Mean() if over_runs is None else over_runs,
    )


def normalised_rms(res) -> tuple:
    """``(normalised, rms_V, rms_gamma_deg, departures)`` of an ensemble run (a batched
    :class:`hsvjax.Simulation`): RMS errors over the samples of the members that fly (NaN when
    none does)."""
    ok = np.asarray(res.ok)
    eV = np.asarray(res.x.V - res.ref.V)[ok]
    eg = np.degrees(np.asarray(res.x.theta - res.x.alpha - res.ref.gamma))[ok]
    rms = lambda a: float(np.sqrt(np.mean(np.square(a)))) if np.size(a) else float("nan")
    rV, rg = rms(eV), rms(eg)
    return float(np.hypot(rV / ERROR_SCALES["V"], rg)), rV, rg, int(np.sum(~ok))


@dataclasses.dataclass
class EnvelopeValidation:
    """Per run: ``normalised`` RMS error (NaN when every vehicle departs), ``rms_V`` (ft/s),
    ``rms_gamma_deg``, ``departures`` (of ``n_vehicles``) and ``max_delta_e_deg`` (the peak
    elevator over the vehicles that fly)."""

    names: tuple
    normalised: np.ndarray
    rms_V: np.ndarray
    rms_gamma_deg: np.ndarray
    departures: np.ndarray
    max_delta_e_deg: np.ndarray
    n_vehicles: int

    @property
    def total_departures(self) -> int:
        return int(np.sum(self.departures))

    def as_dict(self) -> dict:
        return {
            n: dict(
                normalised=float(self.normalised[i]),
                rms_V_ftps=float(self.rms_V[i]),
                rms_gamma_deg=float(self.rms_gamma_deg[i]),
                departures=int(self.departures[i]),
                max_delta_e_deg=float(self.max_delta_e_deg[i]),
            )
            for i, n in enumerate(self.names)
        }

    def ratio_to(self, other: EnvelopeValidation) -> np.ndarray:
        """This normalised error over ``other``'s, run by run (NaN where either departs entirely)."""
        return self.normalised / other.normalised

    def __str__(self):
        lines = [
            f"{'run':18s} {'departures':>10s} {'normalised':>10s} {'RMS V (ft/s)':>12s} "
            f"{'RMS γ (deg)':>11s} {'max |δe| (deg)':>14s}"
        ]
        for i, n in enumerate(self.names):
            lines.append(
                f"{n:18s} {int(self.departures[i]):>5d}/{self.n_vehicles:<4d} "
                f"{self.normalised[i]:10.3f} {self.rms_V[i]:12.3f} {self.rms_gamma_deg[i]:11.4f} "
                f"{self.max_delta_e_deg[i]:14.2f}"
            )
        return "\n".join(lines)


def run_scales(
    ctrl,
    runs: dict,
    vehicles: Vehicle,
    *,
    saturation: AbstractSaturation | str = SmoothClip(),
    **kwargs,
):
    """``{name: scale}`` for :func:`envelope_objective`: each run's normalised RMS error with
    ``ctrl`` on ``vehicles`` under ``saturation`` (default the training's smooth clip), so that each
    run's tracking term is 1 at these gains. A run where every vehicle departs takes the largest
    scale of the others. ``kwargs`` go to :func:`validate`."""
    v = validate(ctrl, runs, vehicles, saturation=saturation, **kwargs)
    ok = np.isfinite(v.normalised) & (v.normalised > 0)
    if not np.any(ok):
        raise ValueError("run_scales: every run departs with these gains; give scales by hand.")
    fallback = float(np.max(v.normalised[ok]))
    return {n: float(v.normalised[i]) if ok[i] else fallback for i, n in enumerate(v.names)}


def validate(
    ctrl,
    runs: dict,
    vehicles: Vehicle,
    *,
    saturation: AbstractSaturation | str = HardClip(),
    max_steps: int = 60_000,
    batch_size: int = 64,
) -> EnvelopeValidation:
    """Fly ``ctrl`` through every run of ``runs`` (``{name: Scenario}``) on every vehicle of the
    batch ``vehicles`` with ``saturation`` (default ``hj.HardClip()``: the physical plant) and tabulate
    the departures and the normalised RMS errors (module notes)."""
    n = int(jnp.shape(vehicles.m)[0])
    first = jax.tree_util.tree_map(lambda a: a[0], vehicles)
    rows = []
    for sc in runs.values():
        c = with_run_limits(ctrl, run_limits(sc, first))
        r = simulate_ensemble(
            vehicles, c, sc, saturation=saturation, max_steps=max_steps, batch_size=batch_size
        )
        nrm, rV, rg, dep = normalised_rms(r)
        de = np.degrees(np.asarray(r.u.delta_e))[np.asarray(r.ok)]
        rows.append((nrm, rV, rg, dep, float(np.nanmax(np.abs(de))) if de.size else math.nan))
    a = np.array(rows, dtype=float).reshape(len(rows), 5)
    return EnvelopeValidation(
        names=tuple(runs),
        normalised=a[:, 0],
        rms_V=a[:, 1],
        rms_gamma_deg=a[:, 2],
        departures=a[:, 3].astype(int),
        max_delta_e_deg=a[:, 4],
        n_vehicles=n,
    )
