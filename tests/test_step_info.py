"""step_info against python-control on the same responses; smooth surrogates: limits, gradients."""

from types import SimpleNamespace

import control
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hsvjax as hj

s = control.tf("s")
SYSTEMS = {
    "underdamped": 4.0 / (s**2 + 0.8 * s + 4.0),
    "overdamped": 1.0 / ((s + 1) * (s + 3)),
    "nonminimum_phase": 2.0 * (1 - s) / ((s + 1) * (s + 2)),
    "negative_gain": -3.0 / (s**2 + 1.2 * s + 2.0),
    "flexible_tail": 1.0 / (s + 1) * (1 + 0.2 * 25 / (s**2 + 0.2 * s + 25)),
}
T = np.linspace(0.0, 20.0, 2001)


@pytest.mark.parametrize("name", sorted(SYSTEMS))
def test_step_info_matches_python_control(name):
    _, y = control.step_response(SYSTEMS[name], T)
    ref = control.step_info(y, T)
    got = hj.step_info(jnp.asarray(y), T).as_dict()
    for k, v in ref.items():
        np.testing.assert_allclose(got[k], v, rtol=1e-12, atol=1e-12, err_msg=k)


def test_step_info_options_and_batch():
    _, y = control.step_response(SYSTEMS["underdamped"], T)
    ref = control.step_info(
        y, T, yfinal=1.05, SettlingTimeThreshold=0.05, RiseTimeLimits=(0.05, 0.95)
    )
    got = hj.step_info(
        y, T, yfinal=1.05, SettlingTimeThreshold=0.05, RiseTimeLimits=(0.05, 0.95)
    ).as_dict()
    for k, v in ref.items():
        np.testing.assert_allclose(got[k], v, rtol=1e-12, err_msg=k)
    ys = np.stack([control.step_response(SYSTEMS[n], T)[1] for n in ("underdamped", "overdamped")])
    batch = hj.step_info(ys, T)
    for i in range(2):
        np.testing.assert_allclose(batch.Overshoot[i], control.step_info(ys[i], T)["Overshoot"])
    jitted = jax.jit(lambda y: hj.step_info(y, T).SettlingTime)(y)
    np.testing.assert_allclose(jitted, control.step_info(y, T)["SettlingTime"])


def test_step_info_nan_yfinal_is_taken_as_given():
    """A NaN ``yfinal`` is a steady-state value that is not finite, not "not given": every metric
    is NaN (Peak and PeakTime inf), as python-control, for one response, a batch and under jit;
    ``yfinal=None`` still means the last sample (a response ending in NaN: NaN metrics too)."""
    _, y = control.step_response(SYSTEMS["underdamped"], T)
    ref = control.step_info(y, T, yfinal=np.nan)
    for got in (
        hj.step_info(y, T, yfinal=np.nan),
        jax.jit(lambda y, yf: hj.step_info(y, T, yfinal=yf))(y, np.nan),
    ):
        for k, v in ref.items():
            np.testing.assert_array_equal(got.as_dict()[k], v, err_msg=k)
    batch = hj.step_info(np.stack([y, y]), T, yfinal=np.array([np.nan, 1.0]))
    assert np.isnan(batch.Overshoot[0]) and np.isnan(batch.SettlingTime[0])
    np.testing.assert_allclose(
        batch.Overshoot[1], control.step_info(y, T, yfinal=1.0)["Overshoot"], rtol=1e-12
    )
    assert np.isfinite(hj.step_info(y, T).Overshoot)  # None: the last sample
    assert np.isnan(hj.step_info(np.append(y[:-1], np.nan), T).Overshoot)
    sm = hj.smooth_step_info(y, T, yfinal=np.nan)
    assert all(np.isnan(getattr(sm, k)) for k in ("rise_time", "overshoot", "peak"))
    assert np.isfinite(hj.smooth_step_info(y, T).overshoot)


def _fake_simulation(y):
    """A Simulation-like object whose gamma = theta - alpha follows ``y`` from a trim of 0.01."""
    n = len(T)
    z = jnp.zeros(n)
    x = hj.State(
        h=z,
        V=z,
        alpha=jnp.full(n, 0.02),
        theta=0.03 + jnp.asarray(y),
        Q=z,
        eta=jnp.zeros((n, 1)),
        eta_dot=jnp.zeros((n, 1)),
    )
    return SimpleNamespace(ts=jnp.asarray(T), x=x, u=None)


def test_step_info_of_a_simulation_output():
    _, y = control.step_response(SYSTEMS["underdamped"], T)
    sim = _fake_simulation(0.01 * y)
    got = hj.step_info(sim, output="gamma")
    ref = control.step_info(0.01 * y, T)
    np.testing.assert_allclose(got.Overshoot, ref["Overshoot"], rtol=1e-9)
    np.testing.assert_allclose(got.SettlingTime, ref["SettlingTime"])
    with pytest.raises(ValueError, match="unknown output"):
        hj.step_info(sim, output="thrust")
    with pytest.raises(ValueError, match="time vector"):
        hj.step_info(np.ones(5))


def _second_order(zeta, wn=2.0):
    """Analytic underdamped step response, differentiable in zeta."""
    t = jnp.asarray(T)
    wd = wn * jnp.sqrt(1 - zeta**2)
    phi = jnp.arccos(zeta)
    return 1 - jnp.exp(-zeta * wn * t) * jnp.sin(wd * t + phi) / jnp.sqrt(1 - zeta**2)


def test_smooth_surrogates_approach_the_exact_metrics():
    y = _second_order(0.3)
    exact = hj.step_info(y, T, yfinal=1.0)
    sm = hj.smooth_step_info(y, T, yfinal=1.0, width=1e-3)
    dt = T[1] - T[0]
    # the soft maximum over n samples exceeds the maximum by at most width log n (in %: x100)
    bound = 100 * 1e-3 * (np.log(len(T)) + np.log(2.0))
    assert exact.Overshoot <= sm.overshoot <= exact.Overshoot + bound
    np.testing.assert_allclose(sm.rise_time, exact.RiseTime, atol=2 * dt)
    np.testing.assert_allclose(sm.settling_time, exact.SettlingTime, atol=2 * dt)
    assert exact.Peak <= sm.peak <= exact.Peak * (1 + 1e-3 * np.log(len(T)))


def test_smooth_metric_gradients_match_finite_differences():
    for name in ("rise_time", "settling_time", "overshoot", "peak"):
        f = lambda z, name=name: getattr(hj.smooth_step_info(_second_order(z), T, yfinal=1.0), name)
        g = jax.grad(f)(0.35)
        h = 1e-6
        fd = (f(0.35 + h) - f(0.35 - h)) / (2 * h)
        np.testing.assert_allclose(g, fd, rtol=1e-4, err_msg=name)
        assert abs(g) > 0
