"""Named scenarios: the papers' simulations as data any controller can be flown through.

A :class:`Scenario` holds the initial flight condition (the plant starts trimmed there), the
reference generator, the duration, the input limits it imposes on the vehicle, whether the plant
includes actuator dynamics, the departure envelope and the default maximum step.

``get(name)`` builds one: ``parker_climb`` (Parker et al. 2007's climb), ``fpa_step`` (the
robustness thesis' 1 degree flight-path-angle step at Mach 10) and ``fpa_step_60s`` (its 60 s variant),
``altitude_profile`` (Sun et al.'s 5000 ft altitude manoeuvre at Mach 8; ``_aero10`` and
``_aero20``: its 10 % and 20 % aerodynamic-uncertainty cases), ``climb_output_feedback`` (Hou
et al. 2015's two-step climb with a speed step, alpha not measured; ``_uncertain``: its uncertain plant)
and ``thermal_tracking`` (Wilcox et al. 2010's tracking run on the thermoelastic plant).
Studies that are more than one simulation are in :mod:`hsvjax.studies` (``hj.studies.run(name)``).
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from . import presets, thermoelastic
from . import uncertainty as unc
from ._trim import FlightCondition, _resolve_condition
from ._vehicle import Vehicle, rad
from .references import AltitudeProfile, ClimbProfile, ConstantMachGamma, PrefilteredSteps


class Scenario(eqx.Module):
    """A closed-loop simulation set-up (see the module docstring).

    How the scenario changes the vehicle it flies (:meth:`apply_limits`), so that what a user
    perturbs on the vehicle stays perturbed:

    * ``limits``: ``(field, value)`` pairs of actuator limits (:data:`LIMIT_FIELDS`, e.g.
      ``("de_max", rad(20))``), set on the plant: they are the scenario's;
    * ``plant_factors``: ``(field, factor)`` pairs that multiply the flown vehicle's own values
      (an uncertainty case: ``("CM_alpha", 1.1)``), so they compose with the user's changes;
    * ``canard_gang``: the gang gain ``k_ec`` the scenario gives a vehicle whose canard is not
      ganged (``k_ec == 0``); a vehicle with its own gang gain keeps it.

    Without actuator states (``actuators=False``) the inputs act on the airframe directly;
    ``input_limits=True`` then holds them within the vehicle's limits (Φ in ``[Phi_min,
    Phi_max]``, the surfaces in ``[de_min, de_max]`` and ``[dc_min, dc_max]``) by the run's
    saturation strategy, as the actuators' commands are held otherwise.

    ``plant_schedule`` (optional) makes the plant time-varying, ``(t, veh) -> veh``;
    ``disturbance`` (optional) adds ``(t, x) -> State`` to the plant's state derivative."""

    name: str = eqx.field(static=True)
    preset: str = eqx.field(static=True)
    condition: FlightCondition
    reference: eqx.Module
    duration: float = eqx.field(static=True)
    limits: tuple = eqx.field(static=True, default=())
    plant_factors: tuple = eqx.field(static=True, default=())
    canard_gang: float | None = eqx.field(static=True, default=None)
    actuators: bool = eqx.field(static=True, default=True)
    input_limits: bool = eqx.field(static=True, default=False)
    canard_input: bool = eqx.field(static=True, default=False)
    max_step: float = eqx.field(static=True, default=0.1)
    n_save: int = eqx.field(static=True, default=401)
    mach_range: tuple = eqx.field(static=True, default=(4.0, 16.0))
    plant_schedule: eqx.Module | None = None
    disturbance: eqx.Module | None = None

    def __check_init__(self):
        _check_scenario(self)
        _check_plant_changes(self)

    def apply_limits(self, veh: Vehicle) -> Vehicle:
        """The plant this scenario flies: ``veh`` with the scenario's actuator ``limits``, its
        ``canard_gang`` where ``veh``'s canard is not ganged, then its ``plant_factors``
        multiplying ``veh``'s values (class notes). Works on batched vehicles too."""
        if self.limits:
            names = [k for k, _ in self.limits]
            veh = eqx.tree_at(
                lambda v: tuple(getattr(v, k) for k in names),
                veh,
                tuple(
                    jnp.broadcast_to(jnp.asarray(val, dtype=float), jnp.shape(getattr(veh, k)))
                    for k, val in self.limits
                ),
            )
        if self.canard_gang is not None:
            k = jnp.asarray(veh.k_ec)
            veh = eqx.tree_at(
                lambda v: v.k_ec, veh, jnp.where(k == 0.0, float(self.canard_gang), k)
            )
        if self.plant_factors:
            names = [k for k, _ in self.plant_factors]
            veh = eqx.tree_at(
                lambda v: tuple(getattr(v, k) for k in names),
                veh,
                tuple(getattr(veh, k) * float(f) for k, f in self.plant_factors),
            )
        return veh

    def with_duration(self, duration: float, n_save: int | None = None) -> Scenario:
        """The same scenario over another duration (s, finite and > 0) with ``n_save`` samples
        (an integer >= 2; default the scenario's). ``ValueError``/``TypeError`` otherwise."""
        _check_real("duration", duration)
        if n_save is not None:
            _check_int("n_save", n_save)
        return dataclasses.replace(
            self,
            duration=float(duration),
            n_save=self.n_save if n_save is None else int(n_save),
        )


def _check_real(name, value):
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.number)):
        raise TypeError(f"Scenario: {name} must be a number, got {value!r}.")


def _check_int(name, value):
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"Scenario: {name} must be an integer, got {value!r}.")


#: the vehicle fields a scenario's ``limits`` may set: the actuators' limits
LIMIT_FIELDS = ("Phi_min", "Phi_max", "de_min", "de_max", "dc_min", "dc_max")


def _check_plant_changes(sc):
    bad = [k for k, _ in sc.limits if k not in LIMIT_FIELDS]
    if bad:
        raise ValueError(
            f"Scenario {sc.name!r}: limits sets {bad}, which are not actuator limits "
            f"({', '.join(LIMIT_FIELDS)}); perturb the plant with plant_factors=((field, factor), "
            "...) (they multiply the flown vehicle's values) or canard_gang=, so that a vehicle "
            "the user perturbs is not overwritten."
        )
    fields = {f.name for f in dataclasses.fields(Vehicle)}
    for k, f in sc.plant_factors:
        if k not in fields:
            raise ValueError(
                f"Scenario {sc.name!r}: plant_factors names {k!r}, not a Vehicle field."
            )
        if not (isinstance(f, (int, float, np.number)) and math.isfinite(f)):
            raise ValueError(
                f"Scenario {sc.name!r}: the plant factor of {k!r} must be a finite number, got {f!r}."
            )
    if sc.canard_gang is not None and not math.isfinite(sc.canard_gang):
        raise ValueError(f"Scenario {sc.name!r}: canard_gang must be finite, got {sc.canard_gang}.")


def _check_scenario(sc):
    """Durations and steps of a scenario, checked when it is built (``duration``, ``max_step``
    and ``n_save`` are static: never traced). A NaN or non-positive duration would give a run with
    no valid sample that reports success."""
    _check_real("duration", sc.duration)
    _check_real("max_step", sc.max_step)
    _check_int("n_save", sc.n_save)
    if not (math.isfinite(sc.duration) and sc.duration > 0):
        raise ValueError(
            f"Scenario {sc.name!r}: duration = {sc.duration!r} s; give a finite duration > 0."
        )
    if not (math.isfinite(sc.max_step) and sc.max_step > 0):
        raise ValueError(
            f"Scenario {sc.name!r}: max_step = {sc.max_step!r} s; give a finite step > 0."
        )
    if sc.n_save < 2:
        raise ValueError(
            f"Scenario {sc.name!r}: n_save = {sc.n_save}; save at least 2 samples (start and end)."
        )
    mr = sc.mach_range
    if (
        len(mr) != 2
        or any(isinstance(m, bool) or not isinstance(m, (int, float, np.number)) for m in mr)
        or not (math.isfinite(mr[0]) and math.isfinite(mr[1]) and 0 <= mr[0] < mr[1])
    ):
        raise ValueError(
            f"Scenario {sc.name!r}: mach_range = {mr!r}; give (low, high) with 0 <= low < high."
        )


def parker_climb(
    veh: Vehicle | None = None, *, duration: float = 400.0, n_save: int = 401
) -> Scenario:
    """Parker et al. 2007's climb from 85,000 ft at qbar = 2000 psf (see :class:`ClimbProfile`)."""
    veh = presets.parker2007() if veh is None else veh
    prof = ClimbProfile.parker2007(rho0=float(veh.rho0), h_rho0=float(veh.h0), hs=float(veh.hs))
    cond = FlightCondition(h=85_000.0, qbar=2000.0)
    return Scenario(
        name="parker_climb",
        preset="parker2007",
        condition=cond,
        reference=prof,
        duration=float(duration),
        n_save=n_save,
        max_step=0.1,
    )


def fpa_step(
    veh: Vehicle | None = None, *, duration: float = 7.0, n_save: int = 141, width: float = 0.0
) -> Scenario:
    """The robustness thesis' step: trim at Mach 10, qbar = 1500 psf; gamma 0 → 1 deg at constant Mach 10; the thesis'
    limits (delta_e within ±20 deg, Phi within [0.1, 1.1])."""
    veh = presets.three_mode() if veh is None else veh
    cond = FlightCondition(mach=10.0, qbar=1500.0)
    h, V, _ = _resolve_condition(veh, cond)
    ref = ConstantMachGamma(
        mach=jnp.asarray(10.0),
        gamma0=jnp.asarray(0.0),
        gamma1=jnp.asarray(rad(1.0)),
        t_step=jnp.asarray(0.0),
        width=jnp.asarray(float(width)),
        h0=h,
        V0=V,
    )
    limits = (("de_min", rad(-20.0)), ("de_max", rad(20.0)), ("Phi_min", 0.1), ("Phi_max", 1.1))
    return Scenario(
        name="fpa_step",
        preset="three_mode",
        condition=cond,
        reference=ref,
        duration=float(duration),
        limits=limits,
        n_save=n_save,
        max_step=0.05,
    )


AERO_FIELDS = (
    "CL_alpha",
    "CL_0",
    "CD_alpha2",
    "CD_alpha",
    "CD_de2",
    "CD_de",
    "CD_dc2",
    "CD_0",
    "CM_alpha2",
    "CM_alpha",
    "CM_0",
    "CM_de",
    "CM_dc",
)
"""The aerodynamic coefficients the altitude-profile uncertainty cases move (all but the surface lift
slopes C_L^de, C_L^dc and the gang gain, as in Sun et al.)."""


def altitude_profile_vehicle(veh: Vehicle | None = None) -> Vehicle:
    """The nominal altitude-profile plant: ``veh`` (default ``three_mode``, the 50 %-fuel vehicle) with the canard
    ganged at the lift-cancelling ``k_ec = -C_L^de / C_L^dc`` and Sun et al.'s limits
    (Φ in [0.1, 1.2], δe within ±0.2618 rad). This is also the design vehicle of their controller."""
    return altitude_profile(veh).apply_limits(_altitude_profile_base(veh))


def _altitude_profile_base(veh):
    return presets.three_mode() if veh is None else veh


def altitude_profile(
    veh: Vehicle | None = None,
    *,
    duration: float = 1200.0,
    n_save: int = 1201,
    aero: float = 0.0,
    gang_error: float = 0.0,
    V_step: float = 0.0,
    t_V_step: float = 0.0,
) -> Scenario:
    """Sun et al.'s altitude manoeuvre (:class:`hsvjax.references.AltitudeProfile`: +5000 ft
    from 100 s to 550 s, back down from 650 s to 1100 s) at Mach 8, 85,000 ft (V0 = 7846.4 ft/s),
    speed held; 1200 s. Plant ``three_mode`` with the canard ganged at ``k_ec = -C_L^de / C_L^dc``
    (of ``veh``; a flown vehicle with its own gang gain keeps it), limits Φ in [0.1, 1.2], δe
    within ±0.2618 rad, actuators on.

    ``aero``: relative offset of every aerodynamic coefficient in :data:`AERO_FIELDS` on the plant
    (0.1 and 0.2 are the paper's two uncertainty cases, registered as ``altitude_profile_aero10`` /
    ``_aero20``; the controller keeps the nominal design vehicle, :func:`altitude_profile_vehicle`).
    ``gang_error``: relative error of the plant's gang gain, ``k_ec = k_ec0 (1 + gang_error)``
    (the paper's Δk_ec; registered ``altitude_profile_gang10`` and ``_gang20``). Both multiply the
    flown vehicle's values (:class:`Scenario`), so they compose with a user's own perturbations.
    ``V_step``: a speed-command step (ft/s) just after ``t_V_step`` (a scenario option; the paper's
    printed "2500 ft/s" does not fit this vehicle). The commands pass through the controller's
    prefilter."""
    base = _altitude_profile_base(veh)
    limits = (
        ("Phi_min", 0.1),
        ("Phi_max", 1.2),
        ("de_min", -0.2618),
        ("de_max", 0.2618),
    )
    factors = tuple((f, 1.0 + float(aero)) for f in AERO_FIELDS) if aero else ()
    if gang_error:
        factors = factors + (("k_ec", 1.0 + float(gang_error)),)
    ref = AltitudeProfile(h0=85_000.0, dh=5000.0, V0=7846.4, V_step=V_step, t_V_step=t_V_step)
    name = "altitude_profile"
    if aero:
        name += f"_aero{round(100 * aero):d}"
    if gang_error:
        name += f"_gang{round(100 * gang_error):d}"
    return Scenario(
        name=name,
        preset="three_mode",
        condition=FlightCondition(h=85_000.0, V=7846.4),
        reference=ref,
        duration=float(duration),
        limits=limits,
        plant_factors=factors,
        canard_gang=-float(base.CL_de) / float(base.CL_dc),
        n_save=n_save,
        max_step=0.05,
    )


def thermal_tracking(
    veh: Vehicle | None = None, *, duration: float = 35.0, n_save: int = 701, disturbance=None
) -> Scenario:
    """Wilcox et al. 2010's thermoelastic tracking run. Plant ``three_mode`` with the canard as
    an independent input and ideal actuators (inputs delta_e, delta_c, Phi act directly, held
    within the vehicle's limits: Φ in [0.05, 1.5], both surfaces within ±30 deg), starting
    trimmed at Mach 7.5, 85,000 ft; the mode frequencies follow the time-varying temperature
    profile (:class:`hsvjax.thermoelastic.ThermalSchedule`) and a bounded disturbance is added to
    the state derivatives (``disturbance``, default :class:`hsvjax.thermoelastic.BoundedDisturbance`:
    the magnitudes of their Fig. 7 except on alpha', which no surface deflection of this model could
    cancel; pass another to change them). Commands
    (:class:`hsvjax.thermoelastic.TrackingManeuver`): +1000 ft/s of velocity and four +-1 deg
    flight-path pulses (the pitch-rate manoeuvres); 35 s."""
    base = presets.three_mode() if veh is None else veh
    cond = FlightCondition(mach=7.5, h=85_000.0)
    schedule = thermoelastic.ThermalSchedule()
    h, V, _ = _resolve_condition(schedule(0.0, base), cond)
    ref = thermoelastic.TrackingManeuver(
        V0=jnp.asarray(V), h0=jnp.asarray(h), gamma0=jnp.asarray(cond.gamma, dtype=float)
    )
    dist = thermoelastic.BoundedDisturbance() if disturbance is None else disturbance
    return Scenario(
        name="thermal_tracking",
        preset="three_mode",
        condition=cond,
        reference=ref,
        duration=float(duration),
        actuators=False,
        input_limits=True,
        canard_input=True,
        n_save=n_save,
        max_step=0.01,
        mach_range=(4.0, 12.0),
        plant_schedule=schedule,
        disturbance=dist,
    )


CLIMB_OUTPUT_FEEDBACK_CORNER = (
    ("CL_alpha", 0.95),
    ("CD_alpha2", 1.05),
    ("CM_alpha", 1.05),
    ("m", 1.10),
    ("Iyy", 0.90),
)
"""The uncertain plant of ``climb_output_feedback_uncertain``: scale factors at a corner of Hou et al.
2015's uncertainty box (C_L^alpha, C_D^alpha^2, C_M^alpha within 5 %, m and I_yy within 10 %): less
lift, more drag, a more unstable pitch moment, a heavier vehicle with less pitch inertia."""


def climb_output_feedback(
    veh: Vehicle | None = None, *, duration: float = 300.0, n_save: int = 601, factors: tuple = ()
) -> Scenario:
    """Hou et al. 2015's climb flown with an output-feedback controller (alpha not measured). Plant
    ``three_mode`` trimmed level at 85,000 ft, 7702.08 ft/s; the altitude command climbs 20,000 ft in two
    10,000 ft steps (0 s and 50 s) and the speed command steps +750 ft/s at 0 s, both through
    second-order prefilters (omega = 0.03 rad/s, zeta = 0.95), in closed form
    (:class:`hsvjax.references.PrefilteredSteps`); 300 s. Limits: delta_e within ±20 deg (the range of the
    paper's elevator fuzzy partition), Phi in [0.05, 1.5]; actuators on.

    ``factors``: ``(vehicle field, scale)`` pairs that perturb the plant (the controller keeps its
    nominal design vehicle); ``climb_output_feedback_uncertain`` uses
    :data:`CLIMB_OUTPUT_FEEDBACK_CORNER`, and :func:`climb_output_feedback_uncertainty` is the box as an
    ``hj.uncertainty.Model`` for Monte Carlo runs."""
    limits = (("de_min", rad(-20.0)), ("de_max", rad(20.0)), ("Phi_min", 0.05), ("Phi_max", 1.5))
    ref = PrefilteredSteps(h0=85_000.0, V0=7702.0808)
    name = "climb_output_feedback_uncertain" if factors else "climb_output_feedback"
    return Scenario(
        name=name,
        preset="three_mode",
        condition=FlightCondition(h=85_000.0, V=7702.0808),
        reference=ref,
        duration=float(duration),
        limits=limits,
        plant_factors=tuple((f, float(k)) for f, k in factors),
        n_save=n_save,
        max_step=0.05,
    )


def climb_output_feedback_uncertainty():
    """Hou et al. 2015's uncertainty box as an ``hj.uncertainty.Model``: C_L^alpha, C_D^alpha^2, C_M^alpha
    uniform within ±5 %, m and I_yy uniform within ±10 % (scale factors, nominal 1)."""
    return unc.Model(
        [
            unc.uniform("CL_alpha", 0.95, 1.05),
            unc.uniform("CD_alpha2", 0.95, 1.05),
            unc.uniform("CM_alpha", 0.95, 1.05),
            unc.uniform("m", 0.9, 1.1),
            unc.uniform("Iyy", 0.9, 1.1),
        ],
        name="climb_output_feedback",
    )


_REGISTRY = {
    "parker_climb": parker_climb,
    "fpa_step": fpa_step,
    "fpa_step_60s": lambda veh=None, **kw: fpa_step(veh, duration=60.0, n_save=601, **kw),
    "altitude_profile": altitude_profile,
    "altitude_profile_aero10": lambda veh=None, **kw: altitude_profile(veh, aero=0.1, **kw),
    "altitude_profile_aero20": lambda veh=None, **kw: altitude_profile(veh, aero=0.2, **kw),
    "altitude_profile_gang10": lambda veh=None, **kw: altitude_profile(veh, gang_error=0.1, **kw),
    "altitude_profile_gang20": lambda veh=None, **kw: altitude_profile(veh, gang_error=0.2, **kw),
    "thermal_tracking": thermal_tracking,
    "climb_output_feedback": climb_output_feedback,
    "climb_output_feedback_uncertain": lambda veh=None, **kw: climb_output_feedback(
        veh, factors=CLIMB_OUTPUT_FEEDBACK_CORNER, **kw
    ),
}
NAMES = tuple(_REGISTRY)


def get(name: str, veh: Vehicle | None = None, **kwargs) -> Scenario:
    """The scenario called ``name`` (one of :data:`NAMES`), built for ``veh`` (default: the
    scenario's preset)."""
    if name not in _REGISTRY:
        raise ValueError(f"Unknown scenario {name!r}; choose one of {NAMES}.")
    return _REGISTRY[name](veh, **kwargs)
