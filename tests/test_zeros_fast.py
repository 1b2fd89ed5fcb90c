"""The fast path of ``hsvjax.poles_zeros`` (square, ``D = 0``, well-conditioned ``C B``: zeros as
eigenvalues of the zero dynamics) against the general shift-and-invert algorithm, scipy's QZ and
python-control; the per-member fallback under ``vmap`` and the batch-level skip of the general
path; gradients through both paths."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference_model as ref
import scipy.linalg
from helpers import make_lin

import hsvjax as hj
import hsvjax._zeros as zm

_lin = make_lin


def _random_square(rng, n, m):
    A = rng.standard_normal((n, n))
    B = rng.standard_normal((n, m))
    C = rng.standard_normal((m, n))
    return A, B, C, np.zeros((m, m))


def _finite(zeros, valid):
    z = np.asarray(zeros)[np.asarray(valid)]
    return z[np.lexsort((z.imag, z.real))]


_zeros_one = jax.jit(lambda A, B, C, D: zm._zeros_one(A, B, C, D, 1e-6, 1e-7))
_zeros_fast = jax.jit(zm._zeros_fast)
_fast_ok = jax.jit(zm._fast_ok)


def _general(A, B, C, D):
    return _finite(*_zeros_one(*(jnp.asarray(a) for a in (A, B, C, D))))


def _nearest_rel(got, want):
    """Largest |got - nearest(want)| / max(|want|, 1) (counts must agree)."""
    got, want = np.asarray(got), np.asarray(want)
    assert got.size == want.size, (got, want)
    if got.size == 0:
        return 0.0
    d = np.abs(got[:, None] - want[None, :]).min(axis=0)
    return float(np.max(d / np.maximum(np.abs(want), 1.0)))


@pytest.mark.parametrize("n, m", [(4, 1), (6, 2), (9, 2), (7, 3)])
def test_fast_path_matches_general_and_qz(n, m):
    rng = np.random.default_rng(100 * n + m)
    for _ in range(3):
        A, B, C, D = _random_square(rng, n, m)
        assert bool(_fast_ok(*(jnp.asarray(a) for a in (A, B, C, D))))
        z, ok = _zeros_fast(jnp.asarray(A), jnp.asarray(B), jnp.asarray(C), jnp.asarray(True))
        fast = _finite(z, ok)
        assert fast.size == n - m
        qz = ref.transmission_zeros(A, B, C, D)
        assert _nearest_rel(fast, qz) < 1e-9
        assert _nearest_rel(fast, _general(A, B, C, D)) < 1e-8
        # The public function takes the fast path here and gives the same zeros.
        pub = hj.poles_zeros(_lin(A, B, C)).finite_zeros()
        np.testing.assert_allclose(np.sort_complex(pub), np.sort_complex(fast), rtol=1e-12)


def test_parker_fast_path_matches_general_and_python_control(parker, parker_trim):
    lin = hj.linearize(parker, parker_trim, inputs=("Phi", "delta_e"), outputs=("V", "gamma"))
    A, B, C, D = zm._balanced(lin)
    assert bool(_fast_ok(A, B, C, D))
    fast = hj.poles_zeros(lin).finite_zeros()
    assert fast.size == 7
    assert _nearest_rel(fast, _general(A, B, C, D)) < 1e-9
    control = pytest.importorskip("control")
    want = control.ss(*(np.asarray(getattr(lin, k)) for k in "ABCD")).zeros()
    assert _nearest_rel(fast, want[np.isfinite(want)]) < 1e-8


def test_fast_path_conditions():
    rng = np.random.default_rng(1)
    A, B, C, D = (jnp.asarray(a) for a in _random_square(rng, 5, 2))
    assert bool(_fast_ok(A, B, C, D))
    # Feedthrough, a singular C B (relative degree 2 in one channel) or a non-finite model: general.
    assert not bool(_fast_ok(A, B, C, D.at[0, 0].set(1e-3)))
    C2 = C.at[1].set(jnp.asarray(scipy.linalg.null_space(np.asarray(B).T)[:, 0]))
    assert not bool(_fast_ok(A, B, C2, D))
    assert not bool(_fast_ok(A.at[0, 0].set(jnp.nan), B, C, D))
    # Nearly singular C B below FAST_RCOND: general (its zeros still come out right).
    Cn = C.at[1].set(C[0] + 1e-9 * C[1])
    assert not bool(_fast_ok(A, B, Cn, D))
    z = hj.poles_zeros(_lin(A, B, Cn)).finite_zeros()
    assert _nearest_rel(z, _general(A, B, Cn, D)) < 1e-10


def test_vmap_mixes_paths_per_member():
    """A batch with one member that needs the general path: every member gets the result it gets
    alone (fast path members the fast zeros, the other one the general algorithm's)."""
    rng = np.random.default_rng(2)
    A, B, C, D = _random_square(rng, 5, 2)
    # Member 1: second output of relative degree 2 (C2 B = 0): C B singular, 2 finite zeros.
    C_rd2 = C.copy()
    C_rd2[1] = scipy.linalg.null_space(B.T)[:, 0]
    lins = [_lin(A, B, C), _lin(A, B, C_rd2), _lin(A + 0.1 * np.eye(5), B, C)]
    batch = jax.tree.map(lambda *a: jnp.stack(a), *lins)
    pzb = jax.jit(jax.vmap(hj.poles_zeros))(batch)
    for i, lin in enumerate(lins):
        pzi = hj.poles_zeros(lin)
        np.testing.assert_array_equal(np.asarray(pzb.is_zero)[i], np.asarray(pzi.is_zero))
        zb = np.asarray(pzb.zeros)[i][np.asarray(pzb.is_zero)[i]]
        np.testing.assert_allclose(zb, pzi.finite_zeros(), rtol=1e-12, atol=1e-12)
    assert [int(k) for k in pzb.n_zeros()] == [3, 2, 3]
    Ab, Bb, Cb, Db = zm._balanced(lins[1])
    assert _nearest_rel(pzb.finite_zeros()[3:5], _general(Ab, Bb, Cb, Db)) < 1e-10


def test_general_path_is_skipped_for_the_whole_batch(parker, key, nominal_condition):
    """Under vmap the fast/general choice is a ``cond`` on one unbatched flag (any member needs
    the general path), so a batch of fast-path members never runs the shift-and-invert solves."""
    lin = hj.linearize(parker, hj.trim(parker, nominal_condition))
    batch = jax.tree.map(lambda a: jnp.stack([a, a, a]), lin)
    jaxpr = jax.make_jaxpr(jax.vmap(hj.poles_zeros))(batch)

    def conds(jpr):
        for eqn in jpr.eqns:
            if eqn.primitive.name == "cond":
                yield eqn
            for p in eqn.params.values():
                for q in p if isinstance(p, (tuple, list)) else (p,):
                    inner = getattr(q, "jaxpr", q)
                    if hasattr(inner, "eqns"):
                        yield from conds(inner)

    # One level of vmap, and two leading batch axes (nested vmaps inside poles_zeros).
    batch2 = jax.tree.map(lambda a: jnp.stack([a, a]), batch)
    for jpr in (jaxpr, jax.make_jaxpr(hj.poles_zeros)(batch2)):
        found = list(conds(jpr.jaxpr))
        assert found, "no cond between the fast and the general path"
        assert all(eqn.invars[0].aval.shape == () for eqn in found)
    assert zm._any_member(jnp.asarray(False)).shape == ()
    flags = jnp.asarray([False, True, False])
    assert jax.vmap(lambda f: zm._any_member(f) & jnp.ones((), bool))(flags).shape == (3,)
    assert bool(jax.vmap(zm._any_member, out_axes=None)(flags))


def test_gradient_fast_path_equals_general_path(monkeypatch):
    """Derivatives of the zeros through the fast path (forward and reverse) equal those through
    the shift-and-invert path (forced with FAST_RCOND = inf)."""
    rng = np.random.default_rng(3)
    A, B, C, _ = _random_square(rng, 6, 2)
    dA = rng.standard_normal((6, 6))

    def make_f():
        # A new closure (and new jit caches) per call: the patched FAST_RCOND is seen when traced.
        def f(t):
            zeros, is_zero = zm.transmission_zeros(_lin(A + t * dA, B, C))
            z = jnp.where(is_zero, zeros, 0.0)
            return jnp.sum(jnp.real(z) ** 2 + 0.5 * jnp.imag(z) ** 2)

        return f

    def derivatives():
        f = make_f()
        grad = jax.jit(jax.grad(f))(0.0)
        tangent = jax.jit(lambda t: jax.jvp(f, (t,), (1.0,))[1])(0.0)
        return jax.jit(f), (grad, tangent)

    f, g_fast = derivatives()
    h = 1e-6
    fd = (f(h) - f(-h)) / (2 * h)
    monkeypatch.setattr(zm, "FAST_RCOND", np.inf)
    _, g_gen = derivatives()
    for a, b in zip(g_fast, g_gen):
        assert float(a) == pytest.approx(float(b), rel=1e-7)
        assert float(a) == pytest.approx(float(fd), rel=1e-5)
