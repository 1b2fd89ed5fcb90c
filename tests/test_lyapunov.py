"""Seed 001 Chapter 4 (hsvjax.tuning.lyapunov): Lyapunov-derivative criterion, random gain search and
the §4.2 bound on K2."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hsvjax as hj
from hsvjax import tuning as an
from hsvjax.controllers.hierarchical import (
    CDMState,
    Hierarchical,
    HierarchicalGains,
    NewHierarchical,
    cdm_state,
    design_model,
)
from hsvjax.references import Reference


@pytest.fixture(scope="module")
def veh3():
    return hj.presets.three_mode()


@pytest.fixture(scope="module")
def grid(veh3):
    return an.condition_grid(veh3, n=2)


@pytest.fixture(scope="module", params=["new", "original"])
def ctrl(request, veh3):
    if request.param == "new":
        return Hierarchical.new(veh3, loop="interim")
    return Hierarchical.original(veh3)


def test_criterion_shapes_and_finiteness(ctrl, veh3, grid):
    cr = an.lyapunov_criterion(ctrl, veh3, grid)
    assert cr.vdot.shape == grid.M.shape
    assert np.isfinite(float(cr.mean)) and np.isfinite(float(cr.max))
    # the counts against the per-condition values, recounted with the thesis' rule
    vdot, de, ar = (np.asarray(a) for a in (cr.vdot, cr.delta_e, cr.alpha_r))
    bad = (vdot >= 0, np.abs(de) > np.radians(20.0), ar > np.radians(10.0))
    assert [int(cr.n_vdot), int(cr.n_delta_e), int(cr.n_alpha_r)] == [int(b.sum()) for b in bad]
    assert int(cr.violations) == int((bad[0] | bad[1] | bad[2]).sum())
    np.testing.assert_allclose(float(cr.mean), vdot.mean(), rtol=1e-12)


def test_criterion_gradient_matches_finite_differences(ctrl, veh3, grid):
    def mean_of(k):
        return an.lyapunov_criterion(
            eqx.tree_at(lambda c: c.gains, ctrl, HierarchicalGains(*k)), veh3, grid
        ).mean

    k0 = jnp.array([0.025, 0.2, 2.0, 5.0])
    g = jax.grad(mean_of)(k0)
    for i in range(4):
        e = jnp.zeros(4).at[i].set(1e-5 * max(1.0, float(k0[i])))
        fd = (mean_of(k0 + e) - mean_of(k0 - e)) / (2 * e[i])
        np.testing.assert_allclose(g[i], fd, rtol=1e-4, atol=1e-9)


def test_criterion_equals_direct_time_derivative(ctrl, veh3, grid):
    """V' of eq. 4.2 = d/dt of V (eq. 4.1) along the closed-loop design-model flow (central
    difference of V over x -/+ dt f(x)) at a few grid points."""
    cr = an.lyapunov_criterion(ctrl, veh3, grid)
    for k in (0, 5, 11):
        g = jax.tree_util.tree_map(lambda a: a[k], grid)
        s = g.state()
        r = Reference(V=0.0, gamma=g.gamma_r, h=g.h, mach=g.M_r)
        a_star = g.alpha_star if isinstance(ctrl, NewHierarchical) else None
        tm = ctrl.terms(s, r, alpha_star=a_star)
        d = design_model(veh3, s, tm.Phi, tm.delta_e)
        dt = 1e-4

        def V_at(sign):
            ss = CDMState(
                M=s.M + sign * dt * d.M,
                gamma=s.gamma + sign * dt * d.gamma,
                alpha=s.alpha + sign * dt * d.alpha,
                Q=s.Q + sign * dt * d.Q,
                h=s.h + sign * dt * d.h,
                theta=s.theta + sign * dt * d.theta,
                eta=s.eta,
                eta_dot=s.eta_dot,
            )
            return an.lyapunov_function(ctrl, ss, r, alpha_star=a_star)

        direct = (V_at(1.0) - V_at(-1.0)) / (2 * dt)
        np.testing.assert_allclose(cr.vdot[k], direct, rtol=1e-5, atol=1e-10)


def test_random_gain_search_deterministic(veh3, grid):
    ctrl = Hierarchical.new(veh3, loop="interim")
    kw = dict(de_limit=jnp.inf)
    a = an.random_gain_search(ctrl, veh3, grid, 64, jax.random.key(1), **kw)
    b = an.random_gain_search(ctrl, veh3, grid, 64, jax.random.key(1), **kw)
    np.testing.assert_array_equal(a.means, b.means)
    assert float(a.gains.K1) == float(b.gains.K1)
    for name, (lo, hi) in an.HIERARCHICAL_RANGES.items():
        v = np.asarray(getattr(a.samples, name))
        assert v.min() >= lo and v.max() <= hi
    # without the elevator check most of these 64 samples pass (52 with this key), so the search
    # must accept some, and its answer is the accepted sample of most negative mean V'
    ok = (np.asarray(a.violations) == 0) & np.isfinite(np.asarray(a.means))
    assert int(a.n_accepted) == int(ok.sum()) > 0
    best = int(np.argmin(np.where(ok, np.asarray(a.means), np.inf)))
    assert float(a.mean) == pytest.approx(float(np.asarray(a.means)[best])) and float(a.mean) < 0
    for name in ("K1", "K2", "K3", "K4"):
        assert float(getattr(a.gains, name)) == float(np.asarray(getattr(a.samples, name))[best])


def test_max_K2_original_puts_alpha_r_at_10_deg(veh3):
    """At K2 = K2_max the original law's own alpha_r (3.33) for a 1 deg flight-path error at M = M_r
    from the level trim is 10 deg. K2_max takes the interim elevator as a parameter; the law solves
    its own by fixed-point iteration, so the two are iterated to agreement."""
    ctrl = Hierarchical.original(veh3)
    tp = hj.trim(veh3, hj.FlightCondition(mach=10.0, qbar=1500.0))
    s = cdm_state(tp.x)
    r = Reference(V=tp.x.V, gamma=jnp.asarray(np.radians(1.0)), h=tp.x.h, mach=jnp.asarray(10.0))
    de_zeta_deg = 0.0
    terms = eqx.filter_jit(lambda c: c.terms(s, r))
    for _ in range(60):  # converges geometrically (ratio ~0.6 here)
        k2 = float(an.max_K2_original(ctrl, veh3, de_zeta_deg=de_zeta_deg))
        c = eqx.tree_at(lambda c: c.gains, ctrl, HierarchicalGains(0.025, k2, 3.8, 5.31))
        tm = terms(c)
        de_zeta_deg = float(np.degrees(tm.delta_e_zeta))
    assert k2 > 0.0
    np.testing.assert_allclose(np.degrees(float(tm.alpha_r)), 10.0, atol=1e-6)
    # and a smaller K2 asks for less
    c = eqx.tree_at(lambda c: c.gains, ctrl, HierarchicalGains(0.025, 0.5 * k2, 3.8, 5.31))
    assert np.degrees(float(c.terms(s, r).alpha_r)) < 10.0
