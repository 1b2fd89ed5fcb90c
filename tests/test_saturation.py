"""Saturation strategies: the three objects against numpy, the names as aliases, clear errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hsvjax as hj
from hsvjax._dynamics import _saturation_key


def test_strategies_match_numpy():
    u = np.linspace(-2.0, 3.0, 101)
    lo, hi = -0.5, 1.0
    np.testing.assert_array_equal(
        np.asarray(hj.HardClip()(jnp.asarray(u), lo, hi)), np.clip(u, lo, hi)
    )
    np.testing.assert_array_equal(np.asarray(hj.NoClip()(jnp.asarray(u), lo, hi)), u)
    for s in (5.0, 20.0, 80.0):
        w = (hi - lo) / s
        softplus = lambda z: np.logaddexp(0.0, z)
        upper = u - w * softplus((u - hi) / w)
        want = upper + w * softplus((lo - upper) / w)
        got = np.asarray(hj.SmoothClip(s)(jnp.asarray(u), lo, hi))
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-14)


def test_sharper_smooth_clip_is_closer_to_the_hard_clip():
    u = jnp.linspace(-2.0, 3.0, 501)
    hard = np.clip(np.asarray(u), 0.0, 1.0)
    err = [
        float(np.max(np.abs(np.asarray(hj.SmoothClip(s)(u, 0.0, 1.0)) - hard)))
        for s in (5.0, 20.0, 80.0)
    ]
    assert err[0] > err[1] > err[2] > 0.0
    # and its derivative does not vanish just beyond the limits (six corner widths), where the
    # hard clip's does
    near = jnp.linspace(-0.3, 1.3, 161)
    g = jax.vmap(jax.grad(lambda x: hj.SmoothClip(20.0)(x, 0.0, 1.0)))(near)
    assert float(jnp.min(g)) > 0.0


def test_names_are_aliases_of_the_objects():
    assert hj.as_saturation("hard") == hj.HardClip()
    assert hj.as_saturation("smooth") == hj.SmoothClip(20.0)
    assert hj.as_saturation("none") == hj.NoClip()
    s = hj.SmoothClip(50.0)
    assert hj.as_saturation(s) is s
    # sweep folders record the defaults by name (folders written before the objects still resume)
    assert _saturation_key(hj.HardClip()) == "hard" and _saturation_key("smooth") == "smooth"
    assert _saturation_key(s) == s
    assert hash(hj.SmoothClip(50.0)) == hash(hj.SmoothClip(50.0))


def test_bad_saturation_is_refused_with_the_choices():
    with pytest.raises(ValueError, match=r"hj.HardClip\(\), hj.SmoothClip\(sharpness\)"):
        hj.as_saturation("soft")
    with pytest.raises(ValueError, match="sharpness must be a number > 0"):
        hj.SmoothClip(-1.0)


def test_simulate_takes_the_objects_and_the_names_alike(three):
    ctrl = hj.controllers.Hierarchical.new(three)
    sc = hj.scenarios.get("fpa_step").with_duration(0.5, n_save=6)
    a = hj.simulate(three, ctrl, sc, saturation="smooth")
    b = hj.simulate(three, ctrl, sc, saturation=hj.SmoothClip())
    for x, y in zip(jax.tree.leaves(a.x), jax.tree.leaves(b.x)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    with pytest.raises(ValueError, match="simulate: saturation must be"):
        hj.simulate(three, ctrl, sc, saturation="clip")
