"""hj.stats against scipy.stats and independent numpy formulas; AD sensitivities against finite
differences (a cheap open-loop case in forward mode, so the derivative compiles quickly)."""

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats

import hsvjax as hj
from hsvjax import stats
from hsvjax import tuning as tu


def test_summary_matches_scipy():
    rng = np.random.default_rng(0)
    y = rng.normal(1.0, 0.07, 3000)
    y[[5, 17]] = np.nan  # two failed runs
    s = stats.summary(y)
    v = y[np.isfinite(y)]
    lo, hi = scipy.stats.t.interval(0.95, v.size - 1, loc=v.mean(), scale=scipy.stats.sem(v))
    np.testing.assert_allclose([s.mean, s.std], [v.mean(), v.std(ddof=1)], rtol=1e-13)
    np.testing.assert_allclose(s.ci, (lo, hi), rtol=1e-13)
    assert (s.n, s.n_failed, s.n_total) == (2998, 2, 3000)
    s90 = stats.summary(v, level=0.9)
    assert s90.ci[1] - s90.ci[0] < s.ci[1] - s.ci[0]
    with pytest.raises(ValueError, match="at least 2"):
        stats.summary(np.array([1.0, np.nan]))


def test_within_bands():
    y = np.array([1.0, 1.04, 0.93, 1.15, 1.3, np.nan, 0.96])
    b = stats.within_bands(y, nominal=1.0)
    np.testing.assert_allclose(b.share, [3 / 6, 4 / 6, 5 / 6])
    np.testing.assert_allclose(b.share_all, [3 / 7, 4 / 7, 5 / 7])
    assert b.n_failed == 1
    b = stats.within_bands(-y, nominal=-1.0)  # relative to |nominal|
    np.testing.assert_allclose(b.share, [3 / 6, 4 / 6, 5 / 6])


def test_regression_matches_seed_formulas():
    """Eqs. 5.4-5.10 written out literally (explicit inverse and hat matrix) on known data."""
    rng = np.random.default_rng(1)
    n, k = 400, 4
    X = np.column_stack(
        [
            rng.uniform(0, 1, n),
            rng.normal(1, 0.02, n),
            rng.normal(1, 0.2, n),
            rng.normal(1, 0.05, n),
        ]
    )
    beta = np.array([0.3, 0.23, 0.0, -0.5, 0.1])
    y = beta[0] + X @ beta[1:] + rng.normal(0, 0.01, n)
    y[3] = np.nan
    r = stats.regression(X, y=y, inputs=("ff", "a", "b", "c"))
    keep = np.isfinite(y)
    A = np.column_stack([np.ones(keep.sum()), X[keep]])
    yy = y[keep]
    AtAi = np.linalg.inv(A.T @ A)
    bhat = AtAi @ A.T @ yy  # 5.6
    H = A @ AtAi @ A.T  # 5.10
    dof = keep.sum() - (k + 1)
    mse = yy @ (np.eye(keep.sum()) - H) @ yy / dof  # 5.9
    C = mse * AtAi  # 5.8
    se = np.sqrt(np.diag(C))
    tq = scipy.stats.t.ppf(0.975, dof)
    np.testing.assert_allclose(r.coef, bhat, rtol=1e-9)
    np.testing.assert_allclose(r.mse, mse, rtol=1e-9)
    np.testing.assert_allclose(r.se, se, rtol=1e-9)
    np.testing.assert_allclose(r.ci_low, bhat - tq * se, rtol=1e-9)  # 5.7
    np.testing.assert_allclose(r.ci_high, bhat + tq * se, rtol=1e-9)
    np.testing.assert_allclose(
        r.p, 2 * scipy.stats.t.sf(np.abs(bhat / se), dof), rtol=1e-7, atol=1e-300
    )
    assert r.n == n - 1 and r.n_failed == 1 and r.dof == dof
    # with this seed every true slope lies in its CI, and the zero slope ("a") is not significant
    assert np.all((r.ci_low <= beta) & (beta <= r.ci_high))
    assert list(r.significant) == [True, True, False, True, True]
    assert "ff" in r.table() and "\na " not in r.table()
    # scipy's simple regression agrees for one input
    lr = scipy.stats.linregress(X[keep, 0], yy)
    r1 = stats.regression(X[:, :1], y=y)
    np.testing.assert_allclose(
        [r1.coef[1], r1.se[1], r1.p[1]], [lr.slope, lr.stderr, lr.pvalue], rtol=1e-8
    )


def test_ad_sensitivities_match_finite_differences(three):
    sc = hj.scenarios.get("fpa_step").with_duration(0.5, n_save=6)
    ctrl = hj.controllers.OpenLoop(offset=lambda t: jnp.stack([0.0 * t, 0.01 * t]))  # elevator ramp
    model = hj.uncertainty.Model(
        [
            hj.uncertainty.fuel_fraction(),
            hj.uncertainty.normal("lift", 2.0, ("lift",)),
            hj.uncertainty.normal("thrust", 2.0, ("thrust",)),
        ]
    )
    # forward mode compiles faster than reverse (about 40 s against 65 s here); both give the same
    # numbers (checked to 1e-9 when this test was written; the notebook uses reverse mode)
    ad = stats.ad_sensitivities(
        three, ctrl, sc, model, outputs=("gamma_final", "alpha_final"), gradient=tu.Forward()
    )
    f, _ = stats._compiled("forward")  # the same compiled forward function ad_sensitivities used
    import diffrax

    opts = (
        ("saturation", "hard"),
        ("rtol", 1e-7),
        ("atol", 1e-7),
        ("max_steps", 100_000),
        ("adjoint", diffrax.ForwardMode()),
    )
    x0 = model.nominal()
    fd = []
    for j, h in enumerate((1e-4, 1e-5, 1e-5)):
        e = jnp.zeros(3).at[j].set(h)
        yp = f(x0 + e, three, ctrl, sc, model.inputs, ("gamma", "alpha"), opts)[0]
        ym = f(x0 - e, three, ctrl, sc, model.inputs, ("gamma", "alpha"), opts)[0]
        fd.append(np.asarray(yp - ym) / (2 * h))
    fd = np.array(fd).T
    for i, o in enumerate(("gamma_final", "alpha_final")):
        assert np.all(np.abs(ad[o]) > 0)
        # central differences of an adaptive solve (rtol 1e-7): agreement to ~1e-3 of the largest
        np.testing.assert_allclose(ad[o], fd[i], rtol=1e-3, atol=1e-4 * np.max(np.abs(fd[i])))


def test_ad_sensitivities_take_the_tuners_gradient_modes():
    import diffrax

    assert stats._gradient_mode(None, None, 3) == (None, "reverse")
    adj, mode = stats._gradient_mode(tu.Forward(), None, 3)
    assert isinstance(adj, diffrax.ForwardMode) and mode == "forward"
    adj, mode = stats._gradient_mode(tu.Reverse(checkpoints=64), None, 3)
    assert isinstance(adj, diffrax.RecursiveCheckpointAdjoint) and adj.checkpoints == 64
    assert stats._gradient_mode(tu.Auto(max_forward=4), None, 3)[1] == "forward"
    assert stats._gradient_mode(tu.Auto(max_forward=4), None, 5)[1] == "reverse"
    with pytest.warns(DeprecationWarning, match="Forward"):
        assert stats._gradient_mode(None, "forward", 3)[1] == "forward"
    with pytest.raises(ValueError, match="not both"):
        stats._gradient_mode(tu.Forward(), "forward", 3)
    with pytest.raises(ValueError, match="'reverse' or 'forward'"):
        stats._gradient_mode(None, "backward", 3)
    with pytest.raises(TypeError, match="hj.tuning.Reverse"):
        stats._gradient_mode("reverse", None, 3)
