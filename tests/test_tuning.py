"""Gain tuning (hsvjax.tuning): parametrisation, CVaR, objective gradients against finite
differences, reproducibility by key, random-search baseline, and CVaR vs mean tuning on a held-out
ensemble."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
import scipy.optimize

import hsvjax as hj
from hsvjax import tuning as tu
from hsvjax.controllers import Hierarchical


@pytest.fixture(scope="module")
def veh3():
    return hj.presets.three_mode()


@pytest.fixture(scope="module")
def lyap_problem(veh3):
    grid = tu.condition_grid(veh3, n=2)
    ctrl = Hierarchical.original(veh3)
    space = tu.hierarchical_space(ctrl)
    return tu.Problem(space, ctrl, tu.lyapunov_objective(veh3, grid))


def test_gain_space_bounds_and_roundtrip():
    apply = lambda c, g: g
    space = tu.GainSpace(
        dict(a=0.3, b=2.0, c=-1.5, d=jnp.array([1.0, 5.0])),
        dict(a=(0.0, 1.0), b=(0.5, math.inf), d=(0.1, 10.0)),
        apply,
    )
    p = space.params()
    g = space.gains(p)
    for k in "abcd":
        np.testing.assert_allclose(g[k], space.initial[k], rtol=1e-12)
    # any unconstrained value maps inside the bounds
    z = {k: jnp.full(jnp.shape(v), s) for (k, v), s in zip(p.items(), (-40.0, 40.0, 1e3, -40.0))}
    g = space.gains(z)
    assert (
        0.0 <= float(g["a"]) <= 1.0 and float(g["b"]) >= 0.5 and np.all(np.asarray(g["d"]) >= 0.1)
    )
    assert float(g["c"]) == 1e3  # unbounded: identity
    with pytest.raises(ValueError, match="outside its bounds"):
        tu.GainSpace(dict(a=2.0), dict(a=(0.0, 1.0)), apply)
    with pytest.raises(ValueError, match="not in this space"):
        tu.GainSpace(dict(a=0.5), dict(a=(0.0, 1.0)), apply, free=("z",))
    # only free gains move
    s2 = space.with_free(("a",))
    assert set(s2.params()) == {"a"}
    np.testing.assert_allclose(s2.gains({"a": jnp.asarray(0.0)})["b"], 2.0)


def test_cvar_is_the_tail_mean_and_its_gradient():
    rng = np.random.default_rng(0)
    c = jnp.asarray(rng.normal(size=40))
    beta = 0.9  # worst 4 of 40
    worst = np.sort(np.asarray(c))[-4:]
    # Rockafellar–Uryasev at the quantile: equals the tail mean up to the quantile's interpolation
    np.testing.assert_allclose(tu.cvar(c, beta), worst.mean(), rtol=0.02)
    # and it is the minimum over t of t + E[(c - t)+]/(1 - beta), checked on a fine grid
    ts = np.linspace(-3, 3, 6001)
    ru = ts + np.mean(np.maximum(np.asarray(c)[None] - ts[:, None], 0.0), axis=1) / (1 - beta)
    np.testing.assert_allclose(float(tu.cvar(c, beta)), ru.min(), rtol=1e-6, atol=1e-6)
    g = np.asarray(jax.grad(lambda x: tu.cvar(x, beta))(c))
    tail = np.asarray(c) > float(jnp.quantile(c, beta))
    np.testing.assert_allclose(g[tail], 1.0 / (len(c) * (1 - beta)), rtol=1e-12)
    np.testing.assert_allclose(g[~tail], 0.0, atol=1e-12)
    np.testing.assert_allclose(tu.cvar(c, 0.0), jnp.mean(c), rtol=1e-12)
    with pytest.raises(ValueError, match="beta"):
        tu.cvar(c, 1.0)


def test_power_mean_between_mean_and_worst_with_its_gradient():
    c = jnp.asarray([0.5, 0.8, 1.0, 1.9, 0.05])
    n = c.size
    pm = tu.PowerMean(4.0)
    ref = float(np.mean(np.asarray(c) ** 4) ** 0.25)
    np.testing.assert_allclose(float(pm(c)), ref, rtol=1e-14)
    # d/dc_i (mean c^p)^(1/p) = c_i^(p-1) PM^(1-p) / n (the stop-gradient scaling changes nothing)
    g = np.asarray(jax.grad(pm)(c))
    np.testing.assert_allclose(g, np.asarray(c) ** 3 * ref**-3 / n, rtol=1e-12)
    np.testing.assert_allclose(float(tu.PowerMean(1.0)(c)), float(jnp.mean(c)), rtol=1e-14)
    assert float(jnp.mean(c)) < float(pm(c)) < float(jnp.max(c))
    np.testing.assert_allclose(float(tu.PowerMean(200.0)(c)), float(jnp.max(c)), rtol=0.01)
    # large costs and exponents do not overflow
    np.testing.assert_allclose(
        float(tu.PowerMean(50.0)(1e20 * c)), 1e20 * float(tu.PowerMean(50.0)(c)), rtol=1e-12
    )
    with pytest.raises(ValueError, match="p must be >= 1"):
        tu.PowerMean(0.5)


def test_lyapunov_objective_gradient_matches_finite_differences(lyap_problem):
    prob = lyap_problem
    p0 = prob.space.params()
    loss = eqx.filter_jit(prob.loss)
    g = eqx.filter_jit(jax.grad(prob.loss))(p0)
    for k in prob.space.free:
        h = 1e-5
        up = {**p0, k: p0[k] + h}
        dn = {**p0, k: p0[k] - h}
        fd = (float(loss(up)) - float(loss(dn))) / (2 * h)
        np.testing.assert_allclose(float(g[k]), fd, rtol=1e-4, atol=1e-6 * max(1.0, abs(fd)))


def test_tuning_is_reproducible_by_key(lyap_problem):
    prob = lyap_problem
    kw = dict(steps=6, starts=8, progress=False)
    a = tu.optimize(prob, key=jax.random.key(5), **kw)
    b = tu.optimize(prob, key=jax.random.key(5), **kw)
    c = tu.optimize(prob, key=jax.random.key(6), **kw)
    assert a.history.cost == b.history.cost
    assert all(np.array_equal(a.gains[k], b.gains[k]) for k in a.gains)
    assert a.history.cost[:8] != c.history.cost[:8]  # different random starts
    assert len(a.history.cost) == 8 + 6 and a.n_evals == 14
    # the reported cost is the cost of the returned gains (recomputed independently of the loop)
    np.testing.assert_allclose(tu.evaluate(prob, a.gains), a.cost, rtol=1e-9)
    # every gain stays inside Table 4.2
    for k, (lo, hi) in tu.HIERARCHICAL_RANGES.items():
        assert lo <= float(a.gains[k]) <= hi


def test_random_search_deterministic_and_best(lyap_problem):
    prob = lyap_problem
    r1 = tu.random_search(prob, 24, jax.random.key(3), batch=8, progress=False)
    r2 = tu.random_search(prob, 24, jax.random.key(3), batch=8, progress=False)
    assert r1.history.cost == r2.history.cost and r1.cost == min(r1.history.cost)
    np.testing.assert_allclose(tu.evaluate(prob, r1.gains), r1.cost, rtol=1e-9)


def test_line_search_needs_a_fixed_objective(lyap_problem):
    with pytest.raises(ValueError, match="fixed objective"):
        tu.optimize(lyap_problem, optax.lbfgs(), resample=True)
    with pytest.raises(TypeError, match="GradientTransformation"):
        tu.optimize(lyap_problem, "adam")


class _PDStepCost(eqx.Module):
    """A small case with a real risk trade-off: the vehicle's pitch axis as a rigid inertia
    ``Iyy * theta'' = u`` under PD control ``u = Kp (r - theta) - Kd theta'``; cost = integral of the
    squared error of a unit step (from the Lyapunov equation) plus a gain penalty. Heavy members
    track worst, so the CVaR optimum has higher gains than the mean optimum."""

    rho: float = 0.02

    def __call__(self, gains, veh):
        kp, kd = gains["Kp"], gains["Kd"]
        inertia = veh.Iyy / 86723.0  # scale of the three_mode preset
        A = jnp.array([[0.0, 1.0], [-kp / inertia, -kd / inertia]])
        # A^T P + P A = -C^T C with C = [1, 0]; ISE = P[0, 0] for e(0) = 1, e'(0) = 0
        eye = jnp.eye(2)
        P = jnp.linalg.solve(
            jnp.kron(eye, A.T) + jnp.kron(A.T, eye), -jnp.array([1.0, 0.0, 0.0, 0.0])
        )
        return P[0] + self.rho * (kp + kd)


def _pd_cost_numpy(kp, kd, inertia, rho=0.02):
    """The same ISE + gain penalty as :class:`_PDStepCost`, from scipy's Lyapunov solver."""
    import scipy.linalg

    A = np.array([[0.0, 1.0], [-kp / inertia, -kd / inertia]])
    P = scipy.linalg.solve_continuous_lyapunov(A.T, -np.diag([1.0, 0.0]))
    return P[0, 0] + rho * (kp + kd)


@pytest.mark.parametrize("name", ["adam", "lbfgs"])
def test_optimizers_reach_the_scipy_optimum(veh3, name):
    """Adam (the default) and optax's L-BFGS on the PD pitch loop of the nominal vehicle find the
    minimiser that scipy's Nelder-Mead finds on an independent (scipy Lyapunov) evaluation."""
    space = tu.GainSpace(dict(Kp=1.0, Kd=1.0), dict(Kp=(1e-3, 1e3), Kd=(1e-3, 1e3)), lambda c, g: g)
    prob = tu.Problem(space, None, tu.Nominal(_PDStepCost(), veh3))
    opt, steps = (tu.default_optimizer(0.05), 400) if name == "adam" else (optax.lbfgs(), 40)
    res = tu.optimize(prob, opt, steps=steps, progress=False, patience=steps)
    ref = scipy.optimize.minimize(
        lambda z: _pd_cost_numpy(*np.exp(z), 1.0),
        np.zeros(2),
        method="Nelder-Mead",
        options=dict(xatol=1e-10, fatol=1e-14, maxiter=4000),
    )
    np.testing.assert_allclose(res.cost, ref.fun, rtol=1e-6)
    np.testing.assert_allclose([res.gains["Kp"], res.gains["Kd"]], np.exp(ref.x), rtol=2e-3)
    assert res.cost < 0.9 * res.initial_cost  # it did move (the start is far from the optimum)
    # evaluations per step: one value-and-gradient for Adam; the line search's trials (at least
    # one, and the starting point on the first step) for L-BFGS
    ev = np.asarray(res.history.evals)
    assert len(ev) == len(res.history.cost)
    if name == "adam":
        assert np.all(ev == 1)
    else:
        assert ev[0] >= 2 and np.all(ev >= 1) and ev.sum() > len(ev)


def test_cvar_tuning_lowers_the_heldout_tail(veh3):
    """Mean vs CVaR(0.75) tuning of a PD pitch loop over an Iyy-perturbed ensemble (±40 %): on a
    held-out ensemble the CVaR-tuned gains have the lower worst quarter (and the mean-tuned gains
    the lower mean: the trade-off is real, not an artefact of one optimiser run being better)."""
    model = hj.uncertainty.scale_model(("Iyy",), rel=0.4)
    train, held = (
        model.sample_vehicles(veh3, jax.random.key(1), 16),
        model.sample_vehicles(veh3, jax.random.key(2), 64),
    )
    space = tu.GainSpace(dict(Kp=1.0, Kd=1.0), dict(Kp=(1e-3, 1e3), Kd=(1e-3, 1e3)), lambda c, g: g)
    cost = _PDStepCost()
    out = {}
    for name, risk in (("mean", tu.Mean()), ("cvar", tu.CVaR(0.75))):
        res = tu.optimize(
            tu.Problem(space, None, tu.Ensemble(cost, train, risk=risk)),
            tu.default_optimizer(0.05),
            steps=300,
            key=jax.random.key(0),
            progress=False,
            patience=300,
        )
        c = np.sort(
            np.asarray(
                tu.Ensemble(cost, held).costs({k: jnp.asarray(v) for k, v in res.gains.items()})
            )
        )
        out[name] = (c.mean(), c[-16:].mean())
    print("held-out (mean, worst-quarter mean):", out)
    assert out["cvar"][1] < out["mean"][1]
    assert out["mean"][0] < out["cvar"][0]


def test_risk_measures_against_numpy():
    c = jnp.asarray(np.random.default_rng(3).normal(size=50))
    np.testing.assert_allclose(tu.Mean()(c), np.mean(np.asarray(c)), rtol=1e-12)
    np.testing.assert_allclose(tu.WorstCase()(c), np.max(np.asarray(c)), rtol=1e-12)
    np.testing.assert_allclose(tu.CVaR(0.9)(c), tu.cvar(c, 0.9), rtol=1e-12)
    with pytest.raises(ValueError, match="beta"):
        tu.CVaR(1.5)
    with pytest.raises(TypeError, match="risk measure"):
        tu.Ensemble(_PDStepCost(), hj.presets.three_mode(), risk="cvar")


def test_ensemble_batching_gives_the_same_costs(veh3):
    # members one at a time (the default up to SEQUENTIAL_UP_TO), in batches with a remainder,
    # or all vmapped: the same per-member costs, and each equal to the member on its own
    vehicles = hj.uncertainty.scale_model(("Iyy",), rel=0.2).sample_vehicles(
        veh3, jax.random.key(5), 5
    )
    gains = {"Kp": jnp.asarray(2.0), "Kd": jnp.asarray(1.5)}
    cost = _PDStepCost()
    alone = [float(cost(gains, jax.tree.map(lambda x: x[i], vehicles))) for i in range(5)]
    for size in (None, 1, 2, 5, 7):
        ens = tu.Ensemble(cost, vehicles, batch_size=size)
        np.testing.assert_allclose(np.asarray(ens.costs(gains)), alone, rtol=1e-12)
    assert tu.SEQUENTIAL_UP_TO >= 3
    for bad in (0, -2, 1.5, True):
        with pytest.raises(ValueError, match="batch_size"):
            tu.Ensemble(cost, vehicles, batch_size=bad)


def test_scale_model_sampler_is_order_independent(veh3):
    model = hj.uncertainty.scale_model(("m", "Iyy"), rel=0.05)
    a = model.sample_vehicles(veh3, jax.random.key(0), 6)
    b = model.sample_vehicles(veh3, jax.random.key(0), 3)
    np.testing.assert_array_equal(np.asarray(a.m)[:3], np.asarray(b.m))
    assert np.all(np.abs(np.asarray(a.m) / float(veh3.m) - 1) <= 0.05)
    assert np.std(np.asarray(a.m)) > 0  # the members differ
    with pytest.raises(ValueError, match="Unknown vehicle field"):
        hj.uncertainty.scale_model(("wingspan",))


# --------------------------------------------------------------------------- simulation cost
@pytest.fixture(scope="module")
def s2_short(veh3):
    sc = hj.scenarios.get("fpa_step").with_duration(1.0, n_save=21)
    ctrl = Hierarchical.new(veh3)
    cost = tu.SimulationCost(sc, rtol=1e-9, atol=1e-9)
    return tu.Problem(
        tu.hierarchical_space(ctrl, bounds=tu.HIERARCHICAL_WIDE), ctrl, tu.Nominal(cost, veh3)
    )


def test_simulation_cost_gradient_matches_finite_differences(s2_short):
    prob = s2_short
    p0 = prob.space.params()
    vg = eqx.filter_jit(jax.value_and_grad(prob.loss))
    v, g = vg(p0)
    loss = eqx.filter_jit(prob.loss)
    assert np.isfinite(float(v)) and float(v) > 0
    for k in ("K2", "K4"):
        h = 1e-4
        fd = (float(loss({**p0, k: p0[k] + h})) - float(loss({**p0, k: p0[k] - h}))) / (2 * h)
        np.testing.assert_allclose(float(g[k]), fd, rtol=2e-3, atol=1e-7)
    terms = prob.objective.terms(prob.ctrl)
    assert set(terms) == {"tracking", "effort", "saturation", "excess", "flex", "departure"}
    np.testing.assert_allclose(sum(float(t) for t in terms.values()), float(v), rtol=1e-9)


def test_budget_curve_is_the_median_best_so_far():
    """hj.plotting.budget_curve: at each budget the median over runs of the last best cost reached
    by then (NaN before a run's first iteration, left out of the median)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = [([1.0, 3.0, 6.0], [5.0, 4.0, 1.0]), ([2.0, 4.0], [6.0, 2.0]), ([1.5, 5.0], [3.0, 3.0])]
    fig, ax = plt.subplots()
    grid, mid = hj.plotting.budget_curve(ax, runs, 6.0, n=6, label="x")
    plt.close(fig)
    np.testing.assert_allclose(grid, [1, 2, 3, 4, 5, 6])
    # budget 1: only run 0 has started (5); 2: 5, 6, 3; 3: 4, 6, 3; 4: 4, 2, 3; 5: 4, 2, 3; 6: 1, 2, 3
    np.testing.assert_allclose(mid, [5.0, 5.0, 4.0, 3.0, 3.0, 2.0])
