"""Uncertainty models: distributions, reproducible order-independent sampling, field mappings."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats

from hsvjax import thermoelastic
from hsvjax import uncertainty as U


def test_sampling_is_a_function_of_key_and_index_only(key):
    model = U.table_5_1("2%")
    rows = np.asarray(model.sample_batch(key, jnp.arange(12)))
    # any order, any split, one at a time: the same numbers
    perm = np.array([7, 3, 11, 0, 5, 1, 2, 4, 6, 8, 9, 10])
    np.testing.assert_array_equal(np.asarray(model.sample_batch(key, perm)), rows[perm])
    shifted = np.asarray(model.sample_batch(key, jnp.arange(6, 18)))
    np.testing.assert_array_equal(shifted[:6], rows[6:])
    other = np.asarray(model.sample_batch(jax.random.key(1), jnp.arange(12)))
    assert not np.allclose(other, rows)
    assert rows.shape == (12, len(model.names)) == (12, 19)


def test_distributions_match_their_laws(key):
    n = 20000
    draw = lambda d: np.asarray(jax.vmap(d.sample)(jax.random.split(key, n)))
    x = draw(U.Normal(2.0, 0.1))  # sigma relative to the mean: 0.2
    assert abs(x.mean() - 2.0) < 4 * 0.2 / np.sqrt(n) and abs(x.std() - 0.2) < 0.01
    assert scipy.stats.kstest((x - 2.0) / 0.2, "norm").pvalue > 1e-3
    t = draw(U.Normal(1.0, 0.2, truncate=1.0))
    assert t.min() >= 0.8 - 1e-12 and t.max() <= 1.2 + 1e-12
    u = draw(U.Uniform(480.0, 790.0))
    assert u.min() >= 480 and u.max() <= 790
    assert scipy.stats.kstest(u, "uniform", args=(480.0, 310.0)).pvalue > 1e-3
    ln = draw(U.LogNormal(1.5, 0.3))
    assert ln.min() > 0 and abs(np.median(ln) / 1.5 - 1) < 0.02
    assert U.Uniform(0.0, 1.0).center == 0.5


def test_param_fields_groups_and_entries(three):
    p = U.Model(
        [
            U.normal("lift", 2.0, ("lift",)),
            U.uniform("thr", 1.0, 1.05, ("beta[0,2,4,6]",)),
            U.Param("m_set", U.Uniform(100.0, 200.0), ("m",), how="set"),
        ]
    )
    v = p.vehicle(three, jnp.array([1.1, 1.02, 150.0]))
    for name in U.GROUPS["lift"]:
        np.testing.assert_allclose(getattr(v, name), 1.1 * getattr(three, name), rtol=1e-15)
    b, b0 = np.asarray(v.beta), np.asarray(three.beta)
    np.testing.assert_allclose(b[[0, 2, 4, 6]], 1.02 * b0[[0, 2, 4, 6]], rtol=1e-15)
    np.testing.assert_array_equal(b[[1, 3, 5, 7]], b0[[1, 3, 5, 7]])
    assert float(v.m) == 150.0 and float(v.CD_0) == float(three.CD_0)
    with pytest.raises(ValueError, match="Unknown vehicle field"):
        U.normal("x", 2.0, ("CL_alfa",))
    with pytest.raises(ValueError, match="unique"):
        U.Model([U.normal("m", 2.0), U.normal("m", 3.0)])
    with pytest.raises(ValueError, match="low"):
        U.Uniform(1.0, 0.0)


def test_derived_mappings(three):
    ff = U.Model([U.fuel_fraction()])
    empty, half, full = (ff.vehicle(three, jnp.array([f])) for f in (0.0, 0.5, 1.0))
    # MODEL.md §8: m(f) = m_50 (0.45 + 0.55 f) / 0.725; the preset is the 50 %-fuel vehicle
    np.testing.assert_allclose([half.m, half.Iyy], [three.m, three.Iyy], rtol=1e-15)
    np.testing.assert_allclose(
        [empty.m, empty.Iyy], [0.45 / 0.725 * three.m, 0.45 / 0.725 * three.Iyy], rtol=1e-15
    )
    np.testing.assert_allclose([full.m, full.Iyy], [three.m / 0.725, three.Iyy / 0.725], rtol=1e-15)
    np.testing.assert_allclose(empty.m / full.m, 0.45, rtol=1e-15)  # empty = 0.45 of full
    np.testing.assert_allclose(ff.nominal(), [0.5])  # the nominal run flies the preset itself
    st = U.Model([U.structural_temperature()])
    # nose 700 F = the 700/300 F reference profile: unchanged; nose 900 F: the 900/500 column
    np.testing.assert_allclose(st.vehicle(three, jnp.array([700.0])).omega, three.omega, rtol=1e-14)
    np.testing.assert_allclose(
        st.vehicle(three, jnp.array([900.0])).omega, [23.0, 49.9, 98.9], rtol=1e-12
    )
    np.testing.assert_allclose(
        st.vehicle(three, jnp.array([2000.0])).omega, [23.0, 49.9, 98.9], rtol=1e-12
    )
    # between the columns: the one interpolation of the table (hsvjax.thermoelastic's monotone
    # cubic), against SciPy's PCHIP on Wilcox et al.'s numbers
    from scipy.interpolate import PchipInterpolator

    table = np.array(
        [
            [24.7, 24.3, 23.9, 23.0, 23.0],
            [53.5, 52.6, 51.8, 50.9, 49.9],
            [106.2, 104.4, 102.7, 101.0, 98.9],
        ]
    )
    ref = PchipInterpolator([300.0, 400.0, 500.0, 600.0, 700.0], table, axis=1)
    np.testing.assert_allclose(
        st.vehicle(three, jnp.array([550.0])).omega, ref(350.0), rtol=1e-12
    )  # nose 550 F: mean 350 F
    np.testing.assert_allclose(U.mode_frequencies(350.0), thermoelastic.mode_frequencies(350.0))
    # differentiable: d omega_1 / dT (nose 650 F, mean 450 F), scaled by omega_1 / table(500 F) = 1
    g = jax.grad(lambda T: st.vehicle(three, jnp.array([T])).omega[0])(650.0)
    np.testing.assert_allclose(g, ref.derivative()(450.0)[0], rtol=1e-10)


def test_correlated_group(key, three):
    corr = np.array([[1.0, 0.8], [0.8, 1.0]])
    c = U.CorrelatedNormal(("lift", "drag"), (("lift",), ("drag",)), [0.05, 0.1], corr)
    model = U.Model([c])
    x = np.asarray(model.sample_batch(key, jnp.arange(20000)))
    np.testing.assert_allclose(np.corrcoef(x.T)[0, 1], 0.8, atol=0.02)
    np.testing.assert_allclose(x.std(axis=0), [0.05, 0.1], rtol=0.03)
    v = model.vehicle(three, jnp.array([1.1, 0.9]))
    np.testing.assert_allclose(
        [v.CL_alpha, v.CD_0], [1.1 * three.CL_alpha, 0.9 * three.CD_0], rtol=1e-15
    )
    with pytest.raises(ValueError, match="positive-definite"):
        U.CorrelatedNormal(("a", "b"), (("m",), ("Iyy",)), [0.1, 0.1], [[1.0, 1.5], [1.5, 1.0]])


def test_table_5_1_levels_and_batched_vehicles(key, three):
    small, big = U.table_5_1("2%"), U.table_5_1("20%")
    assert small.names == big.names and "fuel_fraction" in small.names
    sd = lambda m, nm: float(m.inputs[m.names.index(nm)].dist.sigma)
    assert sd(small, "Iyy") == 0.02 and sd(big, "Iyy") == 0.2 and sd(small, "N_gen") == 0.05
    assert sd(small, "zeta") == sd(big, "zeta") == 0.2
    nom = np.asarray(small.nominal())
    assert (
        nom[small.names.index("T_struct")] == 700.0
        and nom[small.names.index("fuel_fraction")] == 0.5
    )
    # the nominal row leaves the design vehicle unchanged
    for a, b in zip(
        jax.tree_util.tree_leaves(small.vehicle(three, small.nominal())),
        jax.tree_util.tree_leaves(three),
    ):
        np.testing.assert_allclose(a, b, rtol=1e-15)
    # every table_5_1 draw is a physical vehicle (positive masses, frequencies, damping)
    rows = np.asarray(big.sample_batch(key, jnp.arange(2000)))
    vb = big.vehicles(three, rows)
    v3 = big.vehicle(three, jnp.asarray(rows[3]))  # one row, eagerly == member 3 of the batch
    for a, b in zip(jax.tree_util.tree_leaves(vb), jax.tree_util.tree_leaves(v3)):
        np.testing.assert_allclose(a[3], b, rtol=1e-15)
    assert (
        np.all(np.asarray(vb.m) > 0)
        and np.all(np.asarray(vb.omega) > 0)
        and np.all(np.asarray(vb.zeta) > 0)
    )
    with pytest.raises(ValueError, match="2%"):
        U.table_5_1("5%")
    # only the distributions differ between levels: the put-in code (static structure) is the same
    assert (
        eqx.partition(small.inputs, eqx.is_array)[1] == eqx.partition(big.inputs, eqx.is_array)[1]
    )


def test_scale_model_takes_a_distribution_object(key):
    from hsvjax.uncertainty import Distribution, LogNormal, Normal, Uniform

    m = U.scale_model(("m", "Iyy"), dist=Uniform(0.9, 1.1))
    vals = np.asarray(m.sample_batch(key, jnp.arange(400)))
    assert vals.shape == (400, 2) and vals.min() >= 0.9 and vals.max() <= 1.1
    assert vals.min() < 0.92 and vals.max() > 1.08  # the whole interval, not the default ±5 %
    # the names stay aliases: "uniform" is Uniform(1 - rel, 1 + rel), draw for draw
    a = U.scale_model(("m",), rel=0.05).sample_batch(key, jnp.arange(8))
    b = U.scale_model(("m",), dist=Uniform(0.95, 1.05)).sample_batch(key, jnp.arange(8))
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    n = U.scale_model(("m",), dist=Normal(1.0, 0.02, truncate=3.0))
    v = np.asarray(n.sample_batch(key, jnp.arange(2000)))
    assert abs(v.std() - 0.02) < 0.003 and np.all(np.abs(v - 1.0) <= 0.06 + 1e-12)
    assert np.all(
        np.asarray(
            U.scale_model(("m",), dist=LogNormal(1.0, 0.1)).sample_batch(key, jnp.arange(50))
        )
        > 0
    )
    with pytest.raises(ValueError, match="Distribution of the factor"):
        U.scale_model(("m",), dist="triangular")
    with pytest.raises(TypeError):
        Distribution()  # abstract
