"""Samplers of the uncertainty tables (hj.uncertainty.MonteCarlo, Sobol, LatinHypercube): the
inverse CDFs against scipy.stats, rows that depend on (key, i, n) only, the correlation of a
correlated input, and quasi-random points beating Monte Carlo on a smooth mean with a known value."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats

import hsvjax as hj

U = np.array([1e-6, 0.01, 0.2, 0.5, 0.77, 0.999])
unc = hj.uncertainty


@pytest.mark.parametrize(
    "dist, ref",
    [
        (unc.Normal(2.0, 0.1), scipy.stats.norm(2.0, 0.2)),
        (unc.Uniform(-1.0, 3.0), scipy.stats.uniform(-1.0, 4.0)),
        (unc.LogNormal(1.5, 0.3), scipy.stats.lognorm(0.3, scale=1.5)),
        (unc.Normal(1.0, 0.05, truncate=2.0), scipy.stats.truncnorm(-2.0, 2.0, 1.0, 0.05)),
    ],
)
def test_inverse_cdfs_match_scipy(dist, ref):
    np.testing.assert_allclose(np.asarray(dist.ppf(jnp.asarray(U))), ref.ppf(U), rtol=1e-10)


def _model():
    return unc.Model(
        [
            unc.Param("a", unc.Uniform(0.0, 1.0), ("m",)),
            unc.Param("b", unc.Uniform(0.0, 1.0), ("Iyy",)),
            unc.Param("c", unc.Uniform(0.0, 1.0), ("S",)),
        ]
    )


@pytest.mark.parametrize(
    "sampler", [unc.Sobol(), unc.LatinHypercube()], ids=lambda s: type(s).__name__
)
def test_rows_depend_on_key_index_and_n_only(sampler):
    model, key = _model(), jax.random.key(3)
    full = np.asarray(model.sample_batch(key, np.arange(64), n=64, sampler=sampler))
    perm = np.random.default_rng(0).permutation(64)[:20]
    np.testing.assert_array_equal(
        np.asarray(model.sample_batch(key, perm, n=64, sampler=sampler)), full[perm]
    )
    again = np.asarray(model.sample_batch(key, np.arange(64), n=64, sampler=sampler))
    np.testing.assert_array_equal(again, full)
    other_key = np.asarray(
        model.sample_batch(jax.random.key(4), np.arange(64), n=64, sampler=sampler)
    )
    assert not np.allclose(other_key, full)
    # every stratum of a Latin hypercube / every dyadic interval of Sobol' holds one point per axis
    counts = np.stack([np.bincount((full[:, j] * 64).astype(int), minlength=64) for j in range(3)])
    np.testing.assert_array_equal(counts, 1)


def test_quasi_random_means_beat_monte_carlo():
    """Mean of a + b^2 + sin(pi c) over the unit cube (exactly 1/2 + 1/3 + 2/pi): the median error
    over 10 keys at n = 1024 of Sobol' is far below half of Monte Carlo's."""
    model, exact = _model(), 0.5 + 1.0 / 3.0 + 2.0 / math.pi
    f = lambda x: np.mean(x[:, 0] + x[:, 1] ** 2 + np.sin(math.pi * x[:, 2]))
    err = {}
    for name, sampler in (("mc", None), ("sobol", unc.Sobol())):
        err[name] = np.median(
            [
                abs(
                    f(
                        np.asarray(
                            model.sample_batch(
                                jax.random.key(k), np.arange(1024), n=1024, sampler=sampler
                            )
                        )
                    )
                    - exact
                )
                for k in range(10)
            ]
        )
    assert err["sobol"] <= 0.5 * err["mc"], err


def test_correlated_normal_through_its_inverse_cdf():
    corr = np.array([[1.0, 0.6], [0.6, 1.0]])
    model = unc.Model([unc.CorrelatedNormal(("x", "y"), (("m",), ("Iyy",)), [0.02, 0.02], corr)])
    rows = np.asarray(
        model.sample_batch(jax.random.key(0), np.arange(4096), n=4096, sampler=unc.Sobol())
    )
    np.testing.assert_allclose(np.corrcoef(rows.T)[0, 1], 0.6, atol=0.02)
    np.testing.assert_allclose(rows.std(axis=0), 0.02, rtol=0.03)
    np.testing.assert_allclose(rows.mean(axis=0), 1.0, atol=1e-4)


def test_bad_sampler_input_is_a_clear_error(parker):
    model, key = _model(), jax.random.key(0)
    with pytest.raises(ValueError, match="give n"):
        model.sample_batch(key, np.arange(4), sampler=unc.Sobol())
    with pytest.raises(ValueError, match="not all in 0..3"):
        model.sample_batch(key, np.arange(5), n=4, sampler=unc.Sobol())
    with pytest.raises(TypeError, match="sampler must be"):
        model.sample_batch(key, np.arange(4), n=4, sampler="sobol")
    with pytest.raises(ValueError, match="n must be an integer >= 1"):
        unc.Sobol().unit_points(key, 0, 3)
    # the vehicles of a quasi-random table
    vehs = model.sample_vehicles(parker, key, 8, sampler=unc.LatinHypercube())
    assert vehs.m.shape == (8,)
