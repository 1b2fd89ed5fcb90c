"""Scheduled controllers (issue 18): the interpolation and its gradients, the one-point schedule
against the fixed controllers, the closed-form envelope cost against scipy, reproducibility."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import hsvjax as hj
from hsvjax import tuning as tu
from hsvjax.controllers import (
    LQI,
    Bilinear,
    Hierarchical,
    MachQbar,
    NormalizedRBF,
    ScheduledHierarchical,
    ScheduledLQI,
)
from hsvjax.controllers.base import ALL_MEASUREMENTS, measure
from hsvjax.references import Reference

POINTS = jnp.array([[-1.0, -1.0], [-1.0, 1.0], [1.0, -1.0], [1.0, 1.0]])
CONDS = [hj.FlightCondition(mach=8.5, qbar=1500.0), hj.FlightCondition(mach=9.5, qbar=1500.0)]


@pytest.fixture(scope="module")
def sched2(parker):
    return ScheduledLQI.design(parker, CONDS)


@pytest.fixture(scope="module")
def sched1(parker):
    return ScheduledLQI.design(parker, CONDS[:1])


def _perturbed_measurement(ctrl, tp):
    x = tp.state(phi_actuator=True, surface_actuators=True)
    y = x.__class__(
        **{
            k: (None if getattr(x, k) is None else getattr(x, k) * 1.002 + 1e-4)
            for k in ALL_MEASUREMENTS
        }
    )
    return measure(ctrl, y)


# ------------------------------------------------------------------------------- interpolation
@pytest.mark.parametrize(
    "interp",
    [NormalizedRBF(0.7), Bilinear(jnp.array([-1.0, 1.0]), jnp.array([-1.0, 1.0]))],
    ids=["rbf", "bilinear"],
)
def test_weights_are_convex(interp):
    for s in (jnp.array([0.3, -0.2]), jnp.array([-3.0, 2.5]), jnp.array([1.0, 1.0])):
        w = np.asarray(interp.weights(POINTS, s))
        assert np.all(w >= 0) and abs(w.sum() - 1.0) < 1e-12


def test_bilinear_exact_at_nodes_and_linear_between():
    interp = Bilinear(jnp.array([-1.0, 1.0]), jnp.array([-1.0, 1.0]))
    vals = jnp.array([1.0, 2.0, 3.0, 5.0])
    for i, p in enumerate(POINTS):
        assert float(interp.weights(POINTS, p) @ vals) == pytest.approx(float(vals[i]))
    s = jnp.array([0.2, -0.4])
    u, v = (0.2 + 1) / 2, (-0.4 + 1) / 2  # bilinear by hand
    ref = (1 - u) * (1 - v) * 1 + (1 - u) * v * 2 + u * (1 - v) * 3 + u * v * 5
    assert float(interp.weights(POINTS, s) @ vals) == pytest.approx(ref, rel=1e-12)


def test_rbf_gradient_matches_finite_differences():
    interp = NormalizedRBF(0.6)
    vals = jnp.array([1.0, -2.0, 0.5, 3.0])
    f = lambda s: interp.weights(POINTS, s) @ vals
    s0 = jnp.array([0.3, -0.25])
    g = np.asarray(jax.grad(f)(s0))
    h = 1e-6
    fd = [(float(f(s0 + h * e)) - float(f(s0 - h * e))) / (2 * h) for e in jnp.eye(2)]
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-9)


def test_schedule_gradient_wrt_weights_matches_finite_differences(sched2):
    """d K(s) / d (log weights) through the per-point Riccati designs and the interpolation."""
    space = tu.scheduled_lqi_space(sched2)
    p0 = space.params()
    s_h, s_V = 95_000.0, 8800.0

    def f(z):
        c = space.controller(sched2, dict(p0, log10_Qi=z))
        K, K_i = c.gains_at(s_h, s_V)
        return K_i[1, 1] + 1e-3 * K[1, 0]

    z0 = jnp.array([[0.2, -0.1], [0.1, 0.3]])
    g = np.asarray(jax.grad(f)(z0))
    h = 1e-5
    fd = np.zeros_like(g)
    for idx in np.ndindex(*g.shape):
        e = jnp.zeros_like(z0).at[idx].set(h)
        fd[idx] = (float(f(z0 + e)) - float(f(z0 - e))) / (2 * h)
    np.testing.assert_allclose(g, fd, rtol=1e-4, atol=1e-9 * np.max(np.abs(fd)))


# -------------------------------------------------------------------------- one-point reduction
def test_one_point_lqi_is_the_fixed_lqi(parker, sched1):
    tp = hj.trim(parker, CONDS[0])
    fixed = LQI.design(parker, tp)
    np.testing.assert_allclose(np.asarray(sched1.K[0]), np.asarray(fixed.K), rtol=1e-12)
    y = _perturbed_measurement(sched1, tp)
    r = Reference(V=tp.x.V + 20.0, gamma=jnp.asarray(0.01), h=tp.x.h, mach=jnp.asarray(8.5))
    z = jnp.array([3.0, 0.02])
    xc = dict(sched1.init(tp, r), z=z)
    u1, d1 = sched1.step(0.0, y, xc, r)
    u2, d2 = fixed.step(0.0, measure(fixed, y), z, r)
    assert float(u1.Phi) == pytest.approx(float(u2.Phi), rel=1e-12)
    assert float(u1.delta_e) == pytest.approx(float(u2.delta_e), rel=1e-12)
    np.testing.assert_allclose(np.asarray(d1["z"]), np.asarray(d2), rtol=1e-12)
    # redesign with weights: the same as LQI.design with those weights
    sp = tu.scheduled_lqi_space(sched1, states=("V",))
    g = dict(
        log10_Qi=jnp.array([[0.5, -0.3]]),
        log10_R=jnp.array([[0.2, 0.1]]),
        log10_Q=jnp.array([[-0.4]]),
    )
    c = sp.with_gains(sched1, g)
    from hsvjax.controllers.lqr import BRYSON_INTEGRAL, bryson_weights

    q = np.array(bryson_weights(fixed.state_names))
    q[fixed.state_names.index("V")] *= 10**-0.4
    ref = LQI.design(
        parker,
        tp,
        Q=q,
        R=bryson_weights(fixed.input_names) * 10 ** np.array([0.2, 0.1]),
        Qi=bryson_weights(fixed.tracked, BRYSON_INTEGRAL) * 10 ** np.array([0.5, -0.3]),
    )
    np.testing.assert_allclose(np.asarray(c.K_i[0]), np.asarray(ref.K_i), rtol=1e-9)


def test_one_point_hierarchical_is_the_fixed_law(three):
    law = Hierarchical.new(three)
    cond = hj.FlightCondition(mach=10.0, qbar=1500.0)
    sch = ScheduledHierarchical.from_points(law, three, [cond])
    tp = hj.trim(three, cond)
    r = Reference(V=tp.x.V, gamma=jnp.asarray(math.radians(1.0)), h=tp.x.h, mach=jnp.asarray(10.0))
    y = _perturbed_measurement(law, tp)
    xc = law.init(tp, r)
    (u1, _), (u2, _) = sch.step(0.0, y, xc, r), law.step(0.0, y, xc, r)
    assert float(u1.delta_e) == pytest.approx(float(u2.delta_e), rel=1e-12)
    assert float(u1.Phi) == pytest.approx(float(u2.Phi), rel=1e-12)
    # two points with different gains: the flown gains are the interpolated ones
    cond2 = hj.FlightCondition(mach=8.0, qbar=1500.0)
    g = jnp.array([[0.01, 0.1, 1.0, 2.0], [0.03, 0.3, 3.0, 6.0]])
    sch2 = ScheduledHierarchical.from_points(law, three, [cond, cond2], g)
    k = sch2.gains_at(tp.x.h, tp.x.V)
    w = np.asarray(sch2.interpolation.weights(sch2.points, sch2.scheduling(tp.x.h, tp.x.V)))
    assert float(k.K3) == pytest.approx(float(w @ np.asarray(g[:, 2])), rel=1e-12)


def test_bad_input(parker, sched1):
    with pytest.raises(ValueError, match="FlightCondition"):
        ScheduledLQI.design(parker, [])
    with pytest.raises(ValueError, match="feedback states"):
        tu.scheduled_lqi_space(sched1, states=("nonsense",))
    with pytest.raises(ValueError, match="width"):
        NormalizedRBF(0.0)


# ----------------------------------------------------------------------------- envelope cost
def test_quadratic_cost_matches_scipy_lyapunov():
    from hsvjax.tuning.schedules import _quadratic_cost

    rng = np.random.default_rng(0)
    A = rng.normal(size=(6, 6)) - 4.0 * np.eye(6)
    M = rng.normal(size=(6, 6))
    M = M @ M.T
    X0 = rng.normal(size=(6, 2))
    X = scipy.linalg.solve_continuous_lyapunov(A.T, -M)
    J, a = _quadratic_cost(jnp.asarray(A), jnp.asarray(M), jnp.asarray(X0))
    assert float(J) == pytest.approx(np.trace(X0.T @ X @ X0), rel=1e-9)
    assert float(a) == pytest.approx(np.max(np.linalg.eigvals(A).real), rel=1e-12)
    f = lambda s: _quadratic_cost(jnp.asarray(A) + s * jnp.eye(6), jnp.asarray(M), jnp.asarray(X0))[
        0
    ]
    h = 1e-6
    assert float(jax.grad(f)(0.0)) == pytest.approx(
        (float(f(h)) - float(f(-h))) / (2 * h), rel=1e-5
    )


def test_tuning_is_reproducible_by_key(sched2):
    """Random search and Adam on a cheap schedule objective: same key, same result."""
    space = tu.scheduled_lqi_space(sched2)
    sch = MachQbar()

    def objective(c, key=None):
        s = jnp.stack([sch(90_000.0, 8500.0), sch(100_000.0, 9200.0)])
        K_i = jax.vmap(
            lambda x: jnp.tensordot(c.interpolation.weights(c.points, x), c.K_i, axes=1)
        )(s)
        return jnp.sum((K_i[:, 1, 1] - 2.0) ** 2)

    prob = tu.Problem(space, sched2, objective)
    a = tu.random_search(prob, 6, jax.random.key(3), batch=3, progress=False)
    b = tu.random_search(prob, 6, jax.random.key(3), batch=3, progress=False)
    c = tu.random_search(prob, 6, jax.random.key(4), batch=3, progress=False)
    assert a.cost == b.cost and a.history.cost == b.history.cost
    assert a.history.cost != c.history.cost
    r1 = tu.optimize(prob, steps=3, key=jax.random.key(5), progress=False)
    r2 = tu.optimize(prob, steps=3, key=jax.random.key(5), progress=False)
    assert r1.history.cost == r2.history.cost
    assert r1.cost < r1.initial_cost


# ------------------------------------------------------------------------- command limits
def _lsim_commands(Aa, Kf, n, step, omega, zeta, j, ts, Bff, Dff):
    """scipy reference for CommandLimits.command_histories: the closed loop driven by a
    (prefiltered) step of output ``j``'s reference (through its integrator, ``Bff`` into the plant
    states and ``Dff`` straight to the commands), simulated by scipy.signal.lsim."""
    import scipy.signal

    N, m = Aa.shape[0], Kf.shape[0]
    b = np.zeros(N)
    b[:n], b[n + j] = Bff[:, j], -1.0
    if omega > 0:  # prefilter states (y_f, y_f') in front of the loop
        A = np.zeros((N + 2, N + 2))
        A[:N, :N] = Aa
        A[:N, N] = b
        A[N, N + 1] = 1.0
        A[N + 1, N] = -(omega**2)
        A[N + 1, N + 1] = -2 * zeta * omega
        B = np.zeros((N + 2, 1))
        B[N + 1, 0] = omega**2
        Cu = np.hstack([-Kf, Dff[:, j : j + 1], np.zeros((m, 1))])
        D = np.zeros((m, 1))
    else:
        A, B, Cu, D = Aa, b[:, None], -Kf, Dff[:, j : j + 1]
    sys = scipy.signal.StateSpace(A, B, Cu, D)
    t = np.concatenate([[0.0], ts])
    _, y, _ = scipy.signal.lsim(sys, step * np.ones_like(t), t)
    return y[1:]


@pytest.fixture(scope="module")
def random_loop():
    rng = np.random.default_rng(7)
    n, m, p = 5, 2, 2
    A = rng.normal(size=(n, n)) - 2.0 * np.eye(n)
    B = rng.normal(size=(n, m))
    C = rng.normal(size=(p, n))
    K = rng.normal(size=(m, n)) * 0.3
    Ki = rng.normal(size=(m, p)) * 0.3
    Aa = np.block([[A - B @ K, -B @ Ki], [C, np.zeros((p, p))]])
    return Aa, np.hstack([K, Ki]), n


@pytest.mark.parametrize("feedforward", [False, True], ids=["integrators", "reference-states"])
def test_command_histories_match_scipy_lsim(random_loop, feedforward):
    Aa, Kf, n = random_loop
    m, p = Kf.shape[0], Aa.shape[0] - n
    rng = np.random.default_rng(1)
    Bff, Dff = (rng.normal(size=(n, p)), rng.normal(size=(m, p))) if feedforward else (None, None)
    lim = tu.CommandLimits(steps=(2.0, 0.5), omega=(0.8, 0.0), zeta=(0.7, 0.0), horizon=4.0)
    args = (None, None) if not feedforward else (jnp.asarray(Bff), jnp.asarray(Dff))
    du = np.asarray(lim.command_histories(jnp.asarray(Aa), jnp.asarray(Kf), n, *args))
    ts = lim.dt * np.arange(1, du.shape[1] + 1)
    Bff = np.zeros((n, p)) if Bff is None else Bff
    Dff = np.zeros((m, p)) if Dff is None else Dff
    for j, (st, om, ze) in enumerate(zip(lim.steps, lim.omega, lim.zeta)):
        ref = _lsim_commands(Aa, Kf, n, st, om, ze, j, ts, Bff, Dff)
        np.testing.assert_allclose(du[j], ref, rtol=1e-6, atol=1e-9 * np.max(np.abs(ref)))


def test_command_excess_and_its_gradient(random_loop):
    Aa, Kf, n = random_loop
    lim = tu.CommandLimits(steps=(2.0, 0.5), omega=(0.8, 0.0), zeta=(0.7, 0.0), horizon=4.0)
    du = np.asarray(lim.command_histories(jnp.asarray(Aa), jnp.asarray(Kf), n))
    u_trim, scale = np.array([0.3, -0.1]), np.array([0.2, 0.1])
    peak = np.max(np.abs(du), axis=(0, 1))
    lo, hi = u_trim - 0.5 * peak, u_trim + 0.5 * peak
    u = du + u_trim
    over = np.maximum(u - hi, 0.0) + np.maximum(lo - u, 0.0)
    ref = lim.weight * lim.dt * np.sum((over / scale) ** 2)
    f = lambda s: lim.excess(
        jnp.asarray(Aa) + s * jnp.eye(Aa.shape[0]), jnp.asarray(Kf), n, u_trim, lo, hi, scale
    )
    assert ref > 0 and float(f(0.0)) == pytest.approx(ref, rel=1e-9)
    wide = lim.excess(jnp.asarray(Aa), jnp.asarray(Kf), n, u_trim, lo - peak, hi + peak, scale)
    assert float(wide) == 0.0
    h = 1e-6
    assert float(jax.grad(f)(0.0)) == pytest.approx(
        (float(f(h)) - float(f(-h))) / (2 * h), rel=1e-5
    )


def test_envelope_cost_with_limits(parker, sched1):
    vehs = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[None], parker)
    cond = [hj.FlightCondition(mach=9.0, qbar=1500.0)]
    plain = tu.linear_envelope_objective(sched1, vehs, cond)
    mk = lambda lo, hi: tu.CommandLimits(
        steps=(100.0, math.radians(0.5)), omega=(0.5, 0.0), zeta=(0.9, 0.0), lower=lo, upper=hi
    )
    wide = tu.linear_envelope_objective(sched1, vehs, cond, limits=mk((-10.0, -1.0), (10.0, 1.0)))
    tight = tu.linear_envelope_objective(sched1, vehs, cond, limits=mk((0.1, -0.2), (0.5, 0.26)))
    assert float(wide(sched1)) == pytest.approx(float(plain(sched1)), rel=1e-12)
    assert float(tight(sched1)) > float(plain(sched1)) + 1.0
    # the trim commands at the evaluation point are those of the trim
    tp = hj.trim(parker, cond[0])
    np.testing.assert_allclose(np.asarray(tight.u_trim[0, 0]), [tp.u.Phi, tp.u.delta_e], rtol=1e-9)
    with pytest.raises(ValueError, match="one manoeuvre each"):
        tu.linear_envelope_objective(
            sched1, vehs, cond, limits=tu.CommandLimits(steps=(1.0,), omega=(0.0,), zeta=(0.0,))
        )
    with pytest.raises(ValueError, match="one entry per tracked output"):
        tu.CommandLimits(steps=(1.0, 2.0), omega=(0.0,), zeta=(0.0, 0.0))
    with pytest.raises(ValueError, match="must be below"):
        tu.CommandLimits(
            steps=(1.0,), omega=(0.0,), zeta=(0.0,), lower=(1.0, 0.0), upper=(0.5, 1.0)
        )


@pytest.mark.parametrize("op", ["initial", "reference"])
def test_linear_command_history_matches_nonlinear_simulation(parker, op):
    """The envelope objective's model of the closed loop (through the integrators only, or also
    through the V state for operating_point="reference") against a simulation of a small
    prefiltered speed step on the nonlinear vehicle with the same controller."""
    import dataclasses

    cond = hj.FlightCondition(mach=9.0, qbar=1500.0)
    ctrl = ScheduledLQI.design(parker, [cond], operating_point=op)
    vehs = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[None], parker)
    lim = tu.CommandLimits(steps=(2.0, 0.0), omega=(0.5, 0.0), zeta=(0.9, 0.0), horizon=6.0, dt=0.1)
    obj = tu.linear_envelope_objective(ctrl, vehs, [cond], limits=lim)
    A, B, C = obj.A[0, 0], obj.B[0, 0], obj.C[0, 0]
    K, Ki = ctrl.K[0], ctrl.K_i[0]
    n, p = A.shape[0], C.shape[0]
    Aa = jnp.block([[A - B @ K, -B @ Ki], [C, jnp.zeros((p, p))]])
    E = jnp.asarray(ctrl.reference_selection())
    du = lim.command_histories(Aa, jnp.concatenate([K, Ki], 1), n, B @ K @ E, K @ E)[0]
    tp = hj.trim(parker, cond)
    ref = hj.references.PrefilteredSteps(
        h0=tp.x.h, V0=tp.x.V, h_steps=(0.0,), h_times=(0.0,), V_steps=(2.0,), V_times=(0.0,),
        omega=0.5, zeta=0.9,
    )  # fmt: skip
    sc = dataclasses.replace(
        hj.scenarios.get("fpa_step"), preset="parker2007", condition=cond, reference=ref,
        duration=6.0, n_save=61, limits=(),
    )  # fmt: skip
    r = hj.simulate(parker, ctrl, sc)
    u = np.stack([np.asarray(r.u_cmd.Phi), np.asarray(r.u_cmd.delta_e)], -1)[1:] - np.asarray(
        [tp.u.Phi, tp.u.delta_e]
    )
    du = np.asarray(du)
    peak = np.max(np.abs(du), axis=0)
    assert np.all(peak > 0)
    # 0.1-0.2 % measured; the other operating point's model is off by 66-120 %
    np.testing.assert_allclose(u / peak, du / peak, atol=0.01)
