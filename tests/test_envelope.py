"""Anti-windup of the scheduled LQI, the simulation objective over the envelope runs (gradient
against central finite differences), the validation table and the saved schedule."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hsvjax as hj
from hsvjax import tuning as tu
from hsvjax.controllers import BackCalculation, MachQbar, NormalizedRBF, ScheduledLQI

LO, HI = (0.1, math.radians(-20.0)), (1.1, math.radians(20.0))


def _smooth_clip_np(u, lo, hi, sharpness=50.0):
    """The smooth clip written out in numpy (the reference for the controller's limit model)."""
    w = (hi - lo) / sharpness
    up = u - w * np.log1p(np.exp((u - hi) / w))
    return up + w * np.log1p(np.exp((lo - up) / w))


@pytest.fixture(scope="module")
def sched(parker):
    """A two-point schedule (Mach 8 and 9 at q-bar 1500 psf), operating point at the reference."""
    pts = [hj.FlightCondition(mach=m, qbar=1500.0) for m in (8.0, 9.0)]
    return ScheduledLQI.design(
        parker,
        pts,
        scheduling=MachQbar(centre=(9.0, 1500.0), scale=(1.0, 500.0)),
        interpolation=NormalizedRBF(width=0.5),
        operating_point="reference",
    )


# ------------------------------------------------------------------------------- anti-windup
def test_back_calculation_hand_computed():
    """Diagonal K_i: each integrator is bled by gain (u - sat(u)) / k_i of its own channel, and
    not at all within the limits."""
    aw = BackCalculation(gain=0.5, lower=jnp.array(LO), upper=jnp.array(HI))
    K_i = jnp.array([[2.0, 0.0], [0.0, 4.0]])
    u = jnp.array([1.5, 0.0])  # fuel ratio 0.4 beyond its limit, elevator within
    got = np.asarray(aw.correction(K_i, u))
    sat = _smooth_clip_np(1.5, 0.1, 1.1)
    assert abs(sat - 1.1) < 1e-6  # the limit model holds the command at the limit
    sat_de = _smooth_clip_np(0.0, LO[1], HI[1])  # within the limits: the clip leaks < 1e-9
    assert abs(sat_de) < 1e-9
    np.testing.assert_allclose(got, [-0.5 * (sat - 1.5) / 2.0, 0.0], rtol=1e-8, atol=1e-15)
    # the elevator channel beyond its lower limit, the fuel ratio below its lower limit
    u = jnp.array([0.0, -0.5])
    want = [
        -0.5 * (_smooth_clip_np(0.0, 0.1, 1.1) - 0.0) / 2.0,
        -0.5 * (_smooth_clip_np(-0.5, LO[1], HI[1]) + 0.5) / 4.0,
    ]
    np.testing.assert_allclose(np.asarray(aw.correction(K_i, u)), want, rtol=1e-8, atol=1e-15)
    # within the limits the term vanishes
    assert np.max(np.abs(np.asarray(aw.correction(K_i, jnp.array([0.6, 0.05]))))) < 1e-10


def test_back_calculation_relaxes_command_to_limit():
    """For a square invertible (coupled) K_i the integrators' part of the command moves as
    du/dt = gain (sat(u) - u): the command relaxes to its limit at the chosen rate."""
    aw = BackCalculation(gain=2.0, lower=jnp.array(LO), upper=jnp.array(HI))
    K_i = jnp.array([[3.0, -1.0], [0.5, 2.0]])
    u = jnp.array([1.4, -0.6])
    du = -K_i @ aw.correction(K_i, u)
    want = 2.0 * (_smooth_clip_np(np.asarray(u), np.array(LO), np.array(HI)) - np.asarray(u))
    np.testing.assert_allclose(np.asarray(du), want, rtol=1e-7)


def test_scheduled_lqi_anti_windup_in_step(sched, parker):
    """Through the controller: z' = (y - r) + the correction at the controller's own command, and
    a zero rate leaves the controller exactly as without anti-windup."""
    tp = hj.trim(parker, hj.FlightCondition(mach=8.5, qbar=1500.0))
    y = tp.state(phi_actuator=True, surface_actuators=True)
    ref = hj.references.ConstantMachGamma(
        mach=jnp.asarray(8.5),
        gamma0=jnp.asarray(0.0),
        gamma1=jnp.asarray(0.01),
        t_step=jnp.asarray(0.0),
        width=jnp.asarray(0.0),
        h0=tp.x.h,
        V0=tp.x.V,
    )
    r = ref(1.0)
    xc = sched.init(tp, ref(0.0))
    xc = dict(xc, z=jnp.array([-300.0, 2.0]))  # wound-up integrators: commands beyond the limits
    u0, d0 = sched.step(1.0, y, xc, r)
    aw = sched.with_anti_windup(0.7, LO, HI)
    u1, d1 = aw.step(1.0, y, xc, r)
    np.testing.assert_array_equal(np.asarray(u0.Phi), np.asarray(u1.Phi))
    K, K_i = sched.gains_at(y.h, y.V)
    u = jnp.stack([u0.Phi, u0.delta_e])
    assert float(u0.Phi) > 1.1 or float(u0.Phi) < 0.1 or abs(float(u0.delta_e)) > HI[1]
    want = np.asarray(d0["z"]) + np.asarray(aw.anti_windup.correction(K_i, u))
    np.testing.assert_allclose(np.asarray(d1["z"]), want, rtol=1e-12)
    assert np.max(np.abs(np.asarray(d1["z"]) - np.asarray(d0["z"]))) > 1e-6
    off = sched.with_anti_windup(0.0, LO, HI)
    np.testing.assert_array_equal(np.asarray(off.step(1.0, y, xc, r)[1]["z"]), np.asarray(d0["z"]))


def test_anti_windup_errors(sched):
    with pytest.raises(ValueError, match="lower < upper"):
        BackCalculation(gain=1.0, lower=jnp.array([1.0, 0.0]), upper=jnp.array([0.5, 1.0]))
    with pytest.raises(ValueError, match="gain >= 0"):
        BackCalculation(gain=-1.0, lower=jnp.array(LO), upper=jnp.array(HI))
    with pytest.raises(ValueError, match="one limit per command"):
        sched.with_anti_windup(1.0, (0.1,), (1.1,))
    with pytest.raises(ValueError, match="no anti-windup"):
        tu.scheduled_lqi_space(sched, anti_windup=(-2.0, 2.0))
    with pytest.raises(ValueError, match="rate is 0"):
        tu.scheduled_lqi_space(sched.with_anti_windup(0.0, LO, HI), anti_windup=(-2.0, 2.0))


# ------------------------------------------------------------------------- the objective
@pytest.fixture(scope="module")
def short_problem(sched, parker):
    """The simulation objective on two short runs (a 3 s flight-path step and a 4 s speed step at
    Mach 8.5) and one vehicle; the schedule's weights at both points and the anti-windup rate."""
    runs = {
        "gamma": tu.gamma_step(parker, 8.5, 1500.0, duration=3.0),
        "V": tu.speed_step(parker, 8.5, 1500.0, duration=4.0, omega=1.0),
    }
    vehicles = jax.tree_util.tree_map(lambda a: jnp.asarray(a)[None], parker)
    ctrl = sched.with_anti_windup(1.0, LO, HI)
    obj = tu.envelope_objective(runs, vehicles, rtol=1e-9, atol=1e-9, max_steps=4000)
    space = tu.scheduled_lqi_space(ctrl, states=(), anti_windup=(-2.0, 2.0))
    return tu.Problem(space, ctrl, obj), runs, vehicles


@pytest.mark.slow
def test_envelope_objective_gradient_matches_finite_differences(short_problem):
    prob, _, _ = short_problem
    p0 = prob.space.params()
    # move off the symmetric start (every multiplier 1) so that all gains matter
    p0 = {
        k: v + 0.1 * jnp.arange(np.size(v), dtype=float).reshape(jnp.shape(v))
        for k, v in p0.items()
    }
    loss = eqx.filter_jit(lambda p: prob.loss(p))
    value, grad = tu.value_and_grad(prob, p0, gradient=tu.Reverse(checkpoints=2000))
    np.testing.assert_allclose(float(value), float(loss(p0)), rtol=1e-12)
    rng = np.random.default_rng(3)
    for _ in range(2):
        d = {k: jnp.asarray(rng.normal(size=np.shape(v))) for k, v in p0.items()}
        h = 1e-4
        shift = lambda s: {k: p0[k] + s * h * d[k] for k in p0}
        fd = (float(loss(shift(1.0))) - float(loss(shift(-1.0)))) / (2 * h)
        ad = sum(float(jnp.sum(grad[k] * d[k])) for k in p0)
        assert abs(fd) > 1e-4  # the direction moves the cost
        np.testing.assert_allclose(ad, fd, rtol=2e-3)
    assert float(jnp.abs(grad["log10_aw"])) > 0  # the anti-windup rate is tuned too


@pytest.mark.slow
def test_envelope_objective_is_one_per_run_at_its_scales(short_problem, sched):
    """Scaled by run_scales at the starting gains, each run's tracking term is 1 (the training's
    own smooth-saturation runs), and the validation table reports the runs by name."""
    prob, runs, vehicles = short_problem
    ctrl = prob.ctrl
    scales = tu.run_scales(ctrl, runs, vehicles, max_steps=4000)
    obj = tu.envelope_objective(runs, vehicles, scales=scales, rtol=1e-9, atol=1e-9)
    terms = eqx.filter_jit(obj.terms)(ctrl)
    assert set(terms) == set(runs)
    for name in runs:
        np.testing.assert_allclose(float(terms[name]["tracking"]), 1.0, rtol=2e-2)
    v = tu.validate(ctrl, runs, vehicles, max_steps=4000)
    assert v.names == tuple(runs) and v.total_departures == 0
    assert "gamma" in str(v) and np.all(np.isfinite(v.normalised))
    with pytest.raises(ValueError, match="unknown runs"):
        tu.envelope_objective(runs, vehicles, scales={"climb": 1.0})


def test_excess_term_against_the_run(parker, sched):
    """The command-excess term of CostWeights recomputed from the run's saved commands: the time
    mean (trapezoid rule) of the squared excess beyond the limits over their half range."""
    lim = ((0.1, -0.01), (1.1, 0.01))  # an elevator band the trim command is outside of
    w = tu.CostWeights(tracked={"V": 10.0}, excess=2.0, excess_limits=lim)
    sc = tu.gamma_step(parker, 8.5, 1500.0, duration=2.0)
    cost = tu.SimulationCost(sc, weights=w)
    res = cost.simulate(sched, parker)
    got = float(cost.terms_of(res, parker)["excess"])
    ts = np.asarray(res.ts)
    e = np.zeros_like(ts)
    for u, lo, hi in ((res.u_cmd.Phi, 0.1, 1.1), (res.u_cmd.delta_e, -0.01, 0.01)):
        u = np.asarray(u)
        e += (np.maximum(u - hi, 0) ** 2 + np.maximum(lo - u, 0) ** 2) / (0.5 * (hi - lo)) ** 2
    want = 2.0 * np.trapezoid(e, ts) / (ts[-1] - ts[0])
    assert want > 1.0
    np.testing.assert_allclose(got, want, rtol=1e-10)
    with pytest.raises(ValueError, match="excess_limits"):
        tu.CostWeights(excess_limits=((1.1, -0.3), (0.1, 0.3)))


# -------------------------------------------------------------------------- save and reload
def test_schedule_save_load_round_trip(tmp_path, sched, parker):
    """A saved schedule (with anti-windup) reloads to the same controller: equal arrays and
    structure, and the same run to the last bit."""
    ctrl = sched.with_anti_windup(0.37, LO, HI)
    path = ctrl.save(tmp_path / "schedule.json")
    back = ScheduledLQI.load(path)
    a, sa = eqx.partition(ctrl, eqx.is_array)
    b, sb = eqx.partition(back, eqx.is_array)
    assert sa == sb
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    sc = tu.gamma_step(parker, 8.5, 1500.0, duration=2.0)
    r0 = hj.simulate(parker, ctrl, sc)
    r1 = hj.simulate(parker, back, sc)
    np.testing.assert_array_equal(np.asarray(r0.x.gamma), np.asarray(r1.x.gamma))
    (tmp_path / "bad.json").write_text('{"format": "something else"}')
    with pytest.raises(ValueError, match="not a saved ScheduledLQI"):
        ScheduledLQI.load(tmp_path / "bad.json")
