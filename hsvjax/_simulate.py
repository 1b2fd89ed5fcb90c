"""Closed-loop simulation: plant + controller integrated together with diffrax.

The plant starts trimmed at the scenario's initial condition (actuator states at rest). The
combined state ``(plant State, controller state)`` is integrated in *scaled* form (each entry
divided by its typical magnitude), so ``rtol``/``atol`` mean the same for altitude (~1e5 ft) and
angles (~1e-2 rad). The default solver is Tsit5 with a PID step-size controller and a maximum step
(Parker et al. 2007 used Dormand–Prince with max step 0.1 s).

A run that departs — a non-finite state, alpha outside the vehicle's fit envelope or Mach outside
the scenario's envelope — stops at that moment through a diffrax event and is flagged; too many
steps is flagged as well. Saved samples after the end of a run are NaN and ``res.valid`` is False
there. In an ensemble, every member has its own flag and the others are unaffected.

Saturation and gradients: the actuator commands are clipped to the vehicle's limits inside the
plant. With ``saturation=hj.HardClip()`` (the default, the physical plant) the derivative of a
clipped command is zero — the true derivative of that plant, which carries no information about a
saturated channel. For gain tuning use ``saturation=hj.SmoothClip()``: a C-infinity clip
(:func:`hsvjax.smooth_clip`) whose derivative is never exactly zero, so gradient steps can move a
design out of saturation. No jump times are declared: both variants are continuous in the state.

Time-varying plants and disturbances: a scenario may carry ``plant_schedule(t, veh) -> veh`` (the
plant at time t, e.g. mode frequencies following the structural temperature; the trim at t = 0
uses the plant at t = 0) and ``disturbance(t, x) -> State`` (added to the plant's state
derivative). Both default to none, and then nothing changes.
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np

from . import atmosphere
from ._dynamics import (
    STATE_FIELDS,
    AbstractSaturation,
    Forces,
    HardClip,
    Inputs,
    State,
    actual_inputs,
    as_saturation,
    dynamics,
    forces,
    limited_inputs,
    state_scale,
)
from ._trim import trim
from ._vehicle import Vehicle
from .controllers.base import Controller, measure
from .references import Reference


class SimResult(eqx.Enumeration):
    """Outcome of a simulation."""

    successful = ""
    departed = "the vehicle departed (non-finite state, alpha or Mach outside the envelope)"
    max_steps_reached = "the solver took the maximum number of steps (stiff or diverging run)"
    trim_failed = "the initial trim failed or was infeasible"
    solver_failed = "the ODE solver failed"
    nonphysical_vehicle = (
        "the plant is not physical: a non-positive mass, inertia, frequency or time "
        "constant, negative damping, limits out of order or a non-finite coefficient"
    )
    nan_gains = "the controller's gains or design data contain NaN"
    non_finite_start = (
        "the closed loop's derivative is not finite at the start (an infinite gain, reference or "
        "plant coefficient): the run was not integrated"
    )


_RESULT_NAMES = (
    "successful",
    "departed",
    "max_steps_reached",
    "trim_failed",
    "solver_failed",
    "nonphysical_vehicle",
    "nan_gains",
    "non_finite_start",
)


class Simulation(eqx.Module):
    """A simulated trajectory on the save grid ``ts`` (s).

    ``x`` plant states (:class:`hsvjax.State` of time series: ``res.x.V``, ``res.x.alpha``, ...),
    ``xc`` controller states, ``u_cmd`` commanded inputs (before saturation), ``u`` actual inputs
    seen by the airframe (actuator outputs), ``ref`` the scenario's reference, ``forces``
    (:class:`hsvjax.Forces`), ``result`` (:class:`SimResult`), ``t_end`` the time the run reached,
    ``valid`` the mask of samples before ``t_end``, ``num_steps`` the solver steps taken.
    """

    ts: jax.Array
    x: State
    xc: object
    u_cmd: Inputs
    u: Inputs
    ref: Reference
    forces: Forces
    result: SimResult
    t_end: jax.Array
    valid: jax.Array
    num_steps: jax.Array

    @property
    def ok(self):
        return self.result == SimResult.successful

    @property
    def status(self):
        """The outcome by name: ``"successful"``, ``"departed"``, ``"max_steps_reached"``, ...
        (a ``str`` for one run, a numpy array of them for an ensemble; :class:`SimResult` lists
        them with their meanings, ``SimResult[res.result]`` gives the message)."""
        hits = [np.asarray(self.result == getattr(SimResult, n)) for n in _RESULT_NAMES]
        out = np.select(hits, _RESULT_NAMES, default="unknown")
        return str(out) if out.ndim == 0 else out

    def __repr__(self):
        """A short summary (the arrays are the fields): the outcome, how far the run got and its
        samples; for an ensemble, how many members ended how."""
        try:
            status = self.status
            t_end = np.asarray(self.t_end)
        except Exception:  # traced values (inside jit): no numbers to show
            return "Simulation(<traced>)"
        n = int(np.shape(self.ts)[-1])
        if isinstance(status, str):
            return f"Simulation({status}, t_end = {float(t_end):.3f} s, {n} samples)"
        names, counts = np.unique(status, return_counts=True)
        parts = ", ".join(f"{c} {k}" for k, c in zip(names, counts))
        return f"Simulation(ensemble of {status.size}: {parts}; {n} samples each)"

    __str__ = __repr__

    @property
    def gamma(self):
        return self.x.theta - self.x.alpha

    @property
    def mach(self):
        return atmosphere.mach(self.x.h, self.x.V)


def _scale_tree(tree, scale, op):
    return jax.tree_util.tree_map(op, tree, scale)


def initial_state(veh: Vehicle, scenario, tp):
    """Plant state at t = 0 for a scenario: the trim with the scenario's actuator states."""
    return tp.state(
        phi_actuator=scenario.actuators,
        surface_actuators=scenario.actuators,
        canard_actuator=scenario.actuators and scenario.canard_input,
    )


def plant_at(scenario, veh: Vehicle, t) -> Vehicle:
    """The plant at time ``t``: ``veh``, or ``scenario.plant_schedule(t, veh)`` when the scenario
    has a time-varying plant (e.g. mode frequencies following the structural temperature)."""
    schedule = getattr(scenario, "plant_schedule", None)
    return veh if schedule is None else schedule(t, veh)


def closed_loop_rhs(veh, ctrl, scenario, saturation):
    """The closed-loop vector field ``(t, (x, xc)) -> (x_dot, xc_dot)`` in plant units."""

    disturbance = getattr(scenario, "disturbance", None)

    def rhs(t, y):
        x, xc = y
        r = scenario.reference(t)
        u, xc_dot = ctrl.step(t, measure(ctrl, x), xc, r)
        if scenario.canard_input and u.delta_c is None:
            u = Inputs(u.Phi, u.delta_e, jnp.zeros_like(u.delta_e))
        plant = plant_at(scenario, veh, t)
        if scenario.input_limits and not scenario.actuators:
            u = limited_inputs(plant, u, saturation)
        x_dot = dynamics(t, x, u, plant, saturation=saturation)
        if disturbance is not None:
            x_dot = jax.tree_util.tree_map(jnp.add, x_dot, disturbance(t, x))
        return x_dot, xc_dot

    return rhs


def _departed(veh, scenario, x: State):
    finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(v)) for v in jax.tree_util.tree_leaves(x)]))
    mach = atmosphere.mach(x.h, x.V)
    out = (
        (x.alpha < veh.alpha_min)
        | (x.alpha > veh.alpha_max)
        | (mach < scenario.mach_range[0])
        | (mach > scenario.mach_range[1])
    )
    return (~finite) | out


@eqx.filter_jit
def _scaled_vector_field(t, z, veh, ctrl, scenario, saturation, scale, y0):
    """The closed-loop vector field on the solver's flat scaled state ``z``.

    Jitted on its own so that it is traced once per simulation: diffrax evaluates the vector
    field in several places (initial step, first stage, the stage loop, each traced more than
    once), and each evaluation retraces the controller (for feedback linearization, its
    Taylor-mode Lie derivatives). A nested jit with the same arguments reuses the first trace,
    and under ``jvp`` / ``grad`` its derivative's trace too; XLA inlines the call, so the
    compiled program and the numbers are unchanged."""
    _, unravel = jax.flatten_util.ravel_pytree(y0)
    y = _scale_tree(unravel(z), scale, lambda a, s: a * s)
    dy = closed_loop_rhs(veh, ctrl, scenario, saturation)(t, y)
    return jax.flatten_util.ravel_pytree(_scale_tree(dy, scale, lambda a, s: a / s))[0]


@eqx.filter_jit
def _simulate(
    veh,
    ctrl,
    scenario,
    solver,
    rtol,
    atol,
    max_step,
    max_steps,
    saturation,
    adjoint,
    stepsize_controller=None,
):
    veh = scenario.apply_limits(veh)
    tp = trim(
        plant_at(scenario, veh, 0.0),
        scenario.condition,
        throw=False,
        delta_c=0.0 if scenario.canard_input else None,
    )
    x0 = initial_state(veh, scenario, tp)
    xc0 = ctrl.init(tp, scenario.reference(0.0))
    y0 = (x0, xc0)
    scale = (state_scale(x0), ctrl.state_scale(xc0))
    # The solver integrates one flat vector (the scaled state, raveled): its stage sums and error
    # norm are then a few array operations per step instead of a few per state leaf.
    z0, unravel = jax.flatten_util.ravel_pytree(_scale_tree(y0, scale, lambda a, s: a / s))

    # A closed loop whose derivative is already non-finite at the start (an infinite gain or
    # reference) would have the solver shrink its step until max_steps: integrate a still field
    # instead, at the largest step, and flag the run.
    dz0 = jax.lax.stop_gradient(
        _scaled_vector_field(0.0, z0, veh, ctrl, scenario, saturation, scale, y0)
    )
    bad_start = ~jnp.all(jnp.isfinite(dz0))

    def term_fn(t, z, args):
        dz = _scaled_vector_field(t, z, veh, ctrl, scenario, saturation, scale, y0)
        return jnp.where(bad_start, jnp.zeros_like(dz), dz)

    def cond_fn(t, z, args, **kwargs):
        x = _scale_tree(unravel(z), scale, lambda a, s: a * s)[0]
        return _departed(veh, scenario, x)

    ts = jnp.linspace(0.0, scenario.duration, scenario.n_save)
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(term_fn),
        solver,
        t0=0.0,
        t1=scenario.duration,
        dt0=jnp.minimum(0.01, max_step),
        y0=z0,
        saveat=diffrax.SaveAt(ts=ts, t1=True),
        stepsize_controller=(
            diffrax.PIDController(rtol=rtol, atol=atol, dtmax=max_step)
            if stepsize_controller is None
            else stepsize_controller
        ),
        max_steps=max_steps,
        event=diffrax.Event(cond_fn),
        throw=False,
        adjoint=adjoint,
    )
    ys = _scale_tree(jax.vmap(unravel)(sol.ys), scale, lambda a, s: a * s)
    # diffrax puts the final (t1 or event-time) save right after the last grid save it made.
    t_end = jnp.max(jnp.where(jnp.isfinite(sol.ts), sol.ts, -jnp.inf))
    t_end = jnp.where(bad_start, 0.0, t_end)
    valid = ts <= t_end + 1e-9
    x_t, xc_t = jax.tree_util.tree_map(lambda a: a[:-1], ys)
    # Replace samples after the end of the run (diffrax fills them with inf) by NaN, explicitly.
    nanfill = lambda a: jnp.where(valid.reshape((-1,) + (1,) * (a.ndim - 1)), a, jnp.nan)
    x_t = jax.tree_util.tree_map(nanfill, x_t)
    xc_t = jax.tree_util.tree_map(nanfill, xc_t)
    safe = lambda a: jnp.where(valid.reshape((-1,) + (1,) * (a.ndim - 1)), a, a[0])
    x_s = jax.tree_util.tree_map(safe, x_t)
    xc_s = jax.tree_util.tree_map(safe, xc_t)
    refs = jax.vmap(scenario.reference)(ts)

    def post(t, x, xc, r):
        u, _ = ctrl.step(t, measure(ctrl, x), xc, r)
        if scenario.canard_input and u.delta_c is None:
            u = Inputs(u.Phi, u.delta_e, jnp.zeros_like(u.delta_e))
        plant = plant_at(scenario, veh, t)
        ua = actual_inputs(veh, x, u)
        if scenario.input_limits and not scenario.actuators:
            ua = limited_inputs(plant, ua, saturation)
        return u, ua, forces(plant, x, ua.Phi, ua.delta_e, ua.delta_c)

    u_cmd, u_act, f = jax.vmap(post)(ts, x_s, xc_s, refs)
    u_cmd, u_act, f = jax.tree_util.tree_map(nanfill, (u_cmd, u_act, f))

    R = SimResult
    ok = sol.result == diffrax.RESULTS.successful
    event = sol.result == diffrax.RESULTS.event_occurred
    maxs = sol.result == diffrax.RESULTS.max_steps_reached
    result = R.where(
        ~tp.converged,
        R.trim_failed,
        R.where(
            ok,
            R.successful,
            R.where(event, R.departed, R.where(maxs, R.max_steps_reached, R.solver_failed)),
        ),
    )
    result = R.where(tp.converged & bad_start, R.non_finite_start, result)
    # Bad inputs built inside jit/vmap (an uncertainty draw, tuned gains) skip the eager checks:
    # flag them, so they are never counted as runs.
    ctrl_nan = jnp.any(
        jnp.stack(
            [
                jnp.any(jnp.isnan(a))
                for a in jax.tree_util.tree_leaves(ctrl)
                if eqx.is_inexact_array(a)
            ]
            or [jnp.asarray(False)]
        )
    )
    result = R.where(
        ~veh.is_physical(), R.nonphysical_vehicle, R.where(ctrl_nan, R.nan_gains, result)
    )
    return Simulation(
        ts=ts,
        x=x_t,
        xc=xc_t,
        u_cmd=u_cmd,
        u=u_act,
        ref=refs,
        forces=f,
        result=result,
        t_end=t_end,
        valid=valid,
        num_steps=sol.stats["num_steps"],
    )


def simulate(
    veh: Vehicle,
    ctrl: Controller,
    scenario,
    *,
    solver=None,
    rtol: float = 1e-7,
    atol: float = 1e-7,
    max_step: float | None = None,
    max_steps: int = 100_000,
    saturation: AbstractSaturation | str = HardClip(),
    adjoint=None,
    throw: bool = False,
    stepsize_controller=None,
) -> Simulation:
    """Fly ``ctrl`` on the plant ``veh`` through ``scenario``.

    Arguments:
        veh: the plant (possibly a perturbed vehicle; the controller keeps its own design data).
        ctrl: a :class:`hsvjax.controllers.Controller`.
        scenario: a :class:`hsvjax.scenarios.Scenario` (e.g. ``hj.scenarios.get("parker_climb")``).
        solver: a diffrax solver (default ``diffrax.Tsit5()``).
        rtol, atol: tolerances on the *scaled* state (relative to each state's typical size).
        max_step: largest step (s); default the scenario's (0.1 s for Parker et al.'s climb).
        max_steps: solver step cap (explicit, as reverse-mode differentiation needs). The
            three-mode plant's 100 rad/s mode needs ~27,000 steps for the 400 s climb.
        saturation: ``hj.HardClip()`` (the physical clip), ``hj.SmoothClip(sharpness)`` (for
            gradient-based tuning) or ``hj.NoClip()`` (the names "hard", "smooth", "none" are
            accepted too).
        adjoint: diffrax adjoint (default ``RecursiveCheckpointAdjoint()``: checkpointed backprop).
        throw: raise when the run is not successful (default: return the flagged result).
        stepsize_controller: a diffrax step-size controller for the scaled state (default
            ``PIDController(rtol, atol, dtmax=max_step)``; a given one brings its own tolerances), e.g.
            ``diffrax.ConstantStepSize()`` for a fixed step of ``max_step``, or a PID controller
            with ``dtmin``/``force_dtmin`` for a vector field with a discontinuous controller state
            derivative. The first step is ``min(0.01, max_step)``.

    Returns a :class:`Simulation`.
    """
    if not isinstance(ctrl, Controller):
        raise TypeError(
            "simulate(veh, ctrl, scenario): ctrl must be an hsvjax.controllers.Controller."
        )
    saturation = as_saturation(saturation, "simulate")  # names and objects share one program
    _check_compatible(veh, ctrl, scenario, max_steps, saturation)
    _check_gains(ctrl)
    adjoint = diffrax.RecursiveCheckpointAdjoint() if adjoint is None else adjoint
    if solver is None:
        # Tsit5's stages run in a loop that reverse mode must checkpoint; under a forward-mode
        # adjoint a plain loop does, which compiles faster and carries the tangents more cheaply
        # (benchmarks/gradient_cost.py). Any other adjoint may be reversed: keep the checkpointed one.
        forward = isinstance(adjoint, diffrax.ForwardMode)
        solver = diffrax.Tsit5(scan_kind="lax") if forward else diffrax.Tsit5()
    max_step = scenario.max_step if max_step is None else max_step
    # Numbers as arrays so that changing them does not recompile.
    rtol, atol, max_step = (jnp.asarray(v, dtype=float) for v in (rtol, atol, max_step))
    res = _simulate(
        veh,
        ctrl,
        scenario,
        solver,
        rtol,
        atol,
        max_step,
        max_steps,
        saturation,
        adjoint,
        stepsize_controller,
    )
    if throw:
        if res.result.is_traced():
            res = res.result.error_if(res, res.result != SimResult.successful)
        elif not bool(jnp.all(res.result == SimResult.successful)):
            raise RuntimeError(
                f"Simulation of {scenario.name!r} ended early at t = "
                f"{float(jnp.min(res.t_end)):.2f} s: {SimResult[res.result]}"
            )
    return res


def _check_compatible(veh, ctrl, scenario, max_steps, saturation):
    """Clear errors before tracing (issue 31): options, and a controller that cannot fly this plant
    (a deep shape error inside the solver otherwise). Structure only: no array is read."""
    if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
        raise ValueError(f"simulate: max_steps must be an integer >= 1, got {max_steps!r}.")
    if not isinstance(veh, Vehicle):
        raise TypeError(f"simulate(veh, ...): veh must be an hsvjax.Vehicle, got {type(veh)}.")
    name = type(ctrl).__name__
    measures = tuple(ctrl.measures)
    unknown = [m for m in measures if m not in STATE_FIELDS]
    if unknown:
        raise ValueError(f"{name} measures unknown state(s) {unknown}; choose from {STATE_FIELDS}.")
    plant = set(STATE_FIELDS) - {"Phi", "Phi_dot", "delta_e", "delta_c"}
    if scenario.actuators:
        plant |= {"Phi", "Phi_dot", "delta_e"} | ({"delta_c"} if scenario.canard_input else set())
    missing = [m for m in measures if m not in plant]
    if missing:
        raise ValueError(
            f"{name} measures {missing}, which the plant of scenario {scenario.name!r} does not "
            f"have (its states: {[f for f in STATE_FIELDS if f in plant]}; actuator states exist "
            "only when the scenario includes actuators)."
        )
    n = veh.n_modes
    if {"eta", "eta_dot"} & set(measures):
        designs = [
            leaf
            for leaf in jax.tree_util.tree_leaves(ctrl, is_leaf=lambda x: isinstance(x, Vehicle))
            if isinstance(leaf, Vehicle)
        ]
        for d in designs:
            if d.n_modes != n:
                raise ValueError(
                    f"{name} was designed for a vehicle with {d.n_modes} flexible modes "
                    f"({d.name!r}) and reads the flexible states, but the plant {veh.name!r} has "
                    f"{n}: design the controller on a vehicle of the plant's family (e.g. build "
                    "it from hj.presets.get(scenario.preset))."
                )
    _check_reference(scenario)
    inputs = getattr(ctrl, "input_names", None)
    if inputs is None:
        inputs = getattr(getattr(ctrl, "base", None), "input_names", None)
    if inputs is not None and not scenario.canard_input:
        canard = [u for u in inputs if u in ("delta_c", "delta_c_c")]
        if canard:
            raise ValueError(
                f"{name} commands the canard ({canard[0]}), but scenario {scenario.name!r} has no "
                "independent canard input (canard_input=False): design it with inputs "
                "('Phi', 'delta_e') or fly a scenario with canard_input=True."
            )


def _check_reference(scenario):
    """ValueError naming the first NaN of a concrete reference (a traced one is not read). An
    infinite entry may mean "never" (a step time), so only NaN is refused."""
    ref = getattr(scenario, "reference", None)
    for path, leaf in jax.tree_util.tree_leaves_with_path(ref):
        if isinstance(leaf, jax.core.Tracer):
            return  # traced (under jit/vmap): not read here
        if not eqx.is_inexact_array_like(leaf):
            continue
        try:
            values = np.asarray(leaf)
        except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
            return
        if np.any(np.isnan(values)):
            raise ValueError(
                f"scenario {scenario.name!r}: its reference {type(ref).__name__}"
                f"{jax.tree_util.keystr(path)} contains NaN ({values}); give numbers."
            )


def _check_gains(ctrl):
    """ValueError naming the first NaN entry of a concrete controller (traced ones are flagged)."""
    for path, leaf in jax.tree_util.tree_leaves_with_path(ctrl):
        if not eqx.is_inexact_array(leaf):
            continue
        try:
            values = np.asarray(leaf)
        except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
            return
        if np.any(np.isnan(values)):
            raise ValueError(
                f"{type(ctrl).__name__}{jax.tree_util.keystr(path)} contains NaN; give "
                "finite gains (a tuner's NaN step is flagged per run as nan_gains)."
            )


def simulate_ensemble(
    vehicles: Vehicle,
    ctrl: Controller,
    scenario,
    *,
    controller_batched: bool = False,
    batch_size: int = 64,
    **kwargs,
) -> Simulation:
    """:func:`simulate` over a batch of vehicles (leading axis on every leaf) and/or a batch of
    controllers (``controller_batched=True``: every array leaf of ``ctrl`` has the leading axis,
    as ``jax.vmap`` of a constructor gives). Members run ``batch_size`` at a time (vmapped
    chunks in one compiled loop), so memory stays bounded for large ensembles. Every member has its
    own ``result``; a failed member does not affect the others. Pass ``vehicles`` unbatched to
    sweep gains only."""
    veh_batched = jnp.ndim(vehicles.m) == 1
    if not veh_batched and not controller_batched:
        raise ValueError(
            "simulate_ensemble needs a batched vehicle and/or controller_batched=True; "
            "use simulate() for one run."
        )
    kwargs.setdefault("throw", False)
    if kwargs["throw"]:
        raise ValueError(
            "simulate_ensemble flags failed members instead of raising; drop throw=True."
        )
    ctrl_arrays, ctrl_static = eqx.partition(ctrl, eqx.is_array)

    def one(members):
        v, c = members
        v = vehicles if v is None else v
        c = eqx.combine(ctrl_arrays if c is None else c, ctrl_static)
        return simulate(v, c, scenario, **kwargs)

    xs = (vehicles if veh_batched else None, ctrl_arrays if controller_batched else None)
    return jax.lax.map(one, xs, batch_size=batch_size)
