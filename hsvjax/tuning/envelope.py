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


class EnvelopeObjective(eqx.Module):
    """Several runs, each over the same ensemble of vehicles: ``objective(ctrl, key) =
    over_runs([ensemble_r(ctrl_r) for r in runs])``, one compiled call (module notes). ``runs``: one
    :class:`~hsvjax.tuning.Ensemble` of a :class:`~hsvjax.tuning.SimulationCost` per run;
    ``names``: the runs' names; ``limits``: each run's actuator limits (:func:`run_limits`), given
    to the controller's anti-windup for that run (``ctrl_r``, :func:`with_run_limits`). Build with
    :func:`envelope_objective`."""

    runs: tuple
    names: tuple = eqx.field(static=True)
    limits: tuple
    over_runs: AbstractRisk = Mean()

    def __check_init__(self):
        if len(self.runs) != len(self.names) or not self.runs:
            raise ValueError(
                f"EnvelopeObjective: {len(self.runs)} runs and {len(self.names)} names; give one "
                "name per run and at least one run."
            )

    def per_run(self, ctrl, key=None):
        """Each run's cost (risk over the vehicles), (R,)."""
        return jnp.stack(
            [e(with_run_limits(ctrl, lim), key) for e, lim in zip(self.runs, self.limits)]
        )

    def __call__(self, ctrl, key=None):
        return self.over_runs(self.per_run(ctrl, key))

    def terms(self, ctrl, key=None) -> dict:
        """``{run name: {term: mean over the vehicles}}`` (the parts of each run's cost)."""
        out = {}
        for name, e, lim in zip(self.names, self.runs, self.limits):
            c = with_run_limits(ctrl, lim)
            t = jax.vmap(lambda v: e.cost.terms(c, v))(e.members(key))
            out[name] = {k: jnp.mean(v) for k, v in t.items()}
        return out


def envelope_objective(
    runs: dict,
    vehicles: Vehicle,
    *,
    scales=None,
    excess: float = 100.0,
    excess_limits=OPERATING_LIMITS,
    effort: float = 0.01,
    departure: float = 10.0,
    saturation: str = "smooth",
    rtol: float = 1e-6,
    atol: float = 1e-6,
    max_steps: int = 20_000,
    risk: AbstractRisk | None = None,
    over_runs: AbstractRisk | None = None,
) -> EnvelopeObjective:
    """The simulation objective over the envelope runs ``runs`` (``{name: Scenario}``, e.g.
    :func:`envelope_runs`) on the training ``vehicles`` (a batch, leading axis).

    Per run and vehicle, a :class:`~hsvjax.tuning.SimulationCost` with: the squared speed and
    flight-path errors normalised by 10 ft/s and 1 deg and by the run's ``scales[name]`` (default 1;
    :func:`validate`'s ``normalised`` of the starting gains makes each run count alike); the
    squared command excess beyond ``excess_limits`` (weight ``excess``, see
    :class:`~hsvjax.tuning.CostWeights`); command effort (``effort``); the departure barrier and the
    share of a run lost to a departure (``departure``). No time-in-saturation count (the excess
    term replaces it). Simulated with ``saturation`` (``"smooth"`` for gradients) to ``max_steps``
    solver steps. ``risk`` aggregates each run over the vehicles, ``over_runs`` the runs (both
    default :class:`~hsvjax.tuning.Mean`)."""
    if not runs:
        raise ValueError("envelope_objective: give at least one run ({name: Scenario}).")
    scales = {} if scales is None else dict(scales)
    unknown = sorted(set(scales) - set(runs))
    if unknown:
        raise ValueError(
            f"envelope_objective: scales for unknown runs {unknown}; the runs are {list(runs)}."
        )
    ens, limits = [], []
    first = jax.tree_util.tree_map(lambda a: a[0], vehicles)
    for name, sc in runs.items():
        limits.append(run_limits(sc, first))
        s = float(scales.get(name, 1.0))
        if not (math.isfinite(s) and s > 0):
            raise ValueError(f"envelope_objective: scale of run {name!r} must be > 0, got {s}.")
        w = CostWeights(
            tracked={"V": ERROR_SCALES["V"] * s, "gamma": ERROR_SCALES["gamma"] * s},
            effort=effort,
            saturation=0.0,
            departure=departure,
            excess=excess,
            excess_limits=excess_limits,
        )
        cost = SimulationCost(
            sc, weights=w, saturation=saturation, rtol=rtol, atol=atol, max_steps=max_steps
        )
        ens.append(Ensemble(cost, vehicles, risk=risk))
    return EnvelopeObjective(
        runs=tuple(ens),
        names=tuple(runs),
        limits=tuple(limits),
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


def run_scales(ctrl, runs: dict, vehicles: Vehicle, *, saturation: str = "smooth", **kwargs):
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
    saturation: str = "hard",
    max_steps: int = 60_000,
    batch_size: int = 64,
) -> EnvelopeValidation:
    """Fly ``ctrl`` through every run of ``runs`` (``{name: Scenario}``) on every vehicle of the
    batch ``vehicles`` with ``saturation`` (default ``"hard"``: the physical plant) and tabulate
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
