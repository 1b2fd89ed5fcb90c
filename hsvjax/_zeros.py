"""Poles and transmission zeros in JAX (vmappable, differentiable).

JAX has no generalized (QZ) eigensolver, so the Rosenbrock pencil

    P(z) = [[A - z I, B], [C, D]]

is reduced to a standard eigenproblem by shift-and-invert: with ``Ps = [[A - s I, B], [C, D]]``
invertible, ``P(z)`` is singular exactly when ``mu = 1 / (z - s)`` is an eigenvalue of the leading
``n x n`` block of ``Ps^-1``. Infinite zeros are the eigenvalues ``mu = 0``.

When the system has infinite zeros of order > 1 (e.g. relative degree 3 through an actuator),
those ``mu = 0`` form Jordan blocks; rounding splits them into spurious "finite" candidates of size
``eps^(-1/k)`` (about 1e5 for k = 3). Their location depends on the rounding and so on the shift,
while a true finite zero does not: every candidate is therefore computed with **two different
shifts** and kept only if the other shift reproduces it (relative distance below ``tol``). Non-square systems are first squared down with a fixed
orthonormal combination of the extra outputs (or inputs); the square-down adds zeros of its own,
which a rank test on the original pencil removes (smallest singular value of the Rosenbrock matrix
relative to the largest below ``rank_tol``). The model is balanced by the typical
magnitudes of its states, inputs and outputs first (zeros are invariant under that scaling).

**Fast path.** A square system with ``D = 0`` whose ``C B`` is well conditioned (every channel
of relative degree one, as (Phi, delta_e) -> (V, gamma)) has exactly ``n - m`` finite zeros, and no
shifts or checks are needed: they are the eigenvalues of the zero dynamics, the restriction of
``(I - B (C B)^-1 C) A`` to ``ker C`` (an ``(n - m) x (n - m)`` eigenproblem in an orthonormal basis
of ``ker C``; ``C B`` is inverted and the basis built from Householder reflections in plain jnp,
without LAPACK). Each model takes that path when its own ``C B`` passes the test (1-norm
reciprocal condition above ``FAST_RCOND``), else the general shift-and-invert one; under ``vmap``
the general path is skipped altogether when no member of the batch needs it.

Returned zeros are differentiable (through ``jnp.linalg.eig``) for square systems; the validity
mask is not (it is a decision). Under ``vmap`` every LAPACK call runs one model at a time
(``hsvjax._linalg``): a batched call can deadlock jaxlib 0.10's CPU thread pool.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _linalg
from ._linearize import Linearization


class PoleZero(eqx.Module):
    """Poles (eigenvalues of A) and transmission zeros of a linear model.

    ``zeros`` has one slot per state; slots that do not hold a finite zero contain complex
    infinity and are ``False`` in ``is_zero``. For one system ``finite_zeros()`` gives just the
    zeros; for a batch (leading axes) it gives the flattened cloud of all members' zeros.
    """

    poles: jax.Array
    zeros: jax.Array
    is_zero: jax.Array

    def finite_zeros(self) -> np.ndarray:
        """The finite transmission zeros as a numpy array (sorted by real part for one system)."""
        z = np.asarray(self.zeros)[np.asarray(self.is_zero)]
        return z[np.argsort(z.real, kind="stable")] if np.ndim(self.zeros) == 1 else z

    def n_zeros(self):
        """Number of finite zeros (per member for a batch)."""
        return jnp.sum(self.is_zero, axis=-1)

    def rightmost_zero(self):
        """The finite zero with the largest real part (differentiable; ``-inf`` if there is none)."""
        re = jnp.where(self.is_zero, jnp.real(self.zeros), -jnp.inf)
        idx = jnp.argmax(re, axis=-1)
        z = jnp.take_along_axis(self.zeros, idx[..., None], axis=-1)[..., 0]
        return jnp.where(jnp.any(self.is_zero, axis=-1), z, -jnp.inf + 0j)


def _balanced(lin: Linearization):
    sx, su, sy = lin.scales()
    A = lin.A * sx[None, :] / sx[:, None]
    B = lin.B * su[None, :] / sx[:, None]
    C = lin.C * sx[None, :] / sy[:, None]
    D = lin.D * su[None, :] / sy[:, None]
    return A, B, C, D


def _square_down(B, C, D, seed=12345):
    n, m = B.shape
    p = C.shape[0]
    if p == m:
        return B, C, D
    k, big = min(p, m), max(p, m)
    # A fixed, well-conditioned combination (deterministic: no key needed).
    W = np.linalg.qr(np.random.default_rng(seed).standard_normal((big, k)))[0]
    W = jnp.asarray(W)
    if p > m:
        return B, W.T @ C, W.T @ D
    return B @ W, C, D @ W


def _candidates(A, B, C, D, s):
    """Candidate finite zeros ``s + 1/mu`` and a mask of the eigenvalues ``mu`` that are not 0."""
    n, m = B.shape
    top = jnp.concatenate([A - s * jnp.eye(n), B], axis=1)
    bottom = jnp.concatenate([C, D], axis=1)
    Ps = jnp.concatenate([top, bottom], axis=0)
    rhs = jnp.concatenate([jnp.eye(n), jnp.zeros((m, n))], axis=0)
    W = _linalg.solve(Ps, rhs)[:n, :]  # leading n x n block of Ps^-1
    mu = _linalg.eigvals(W)
    big = jnp.abs(mu) > 1e-14 * (1.0 + jnp.max(jnp.abs(W)))
    mu_safe = jnp.where(big, mu, 1.0)
    return jnp.where(big, s + 1.0 / mu_safe, jnp.inf + 0j), big


def _rank_ratio(A, B, C, D, z):
    n = A.shape[0]
    top = jnp.concatenate([A.astype(complex) - z * jnp.eye(n), B.astype(complex)], axis=1)
    bottom = jnp.concatenate([C, D], axis=1).astype(complex)
    R = jnp.concatenate([top, bottom], axis=0)
    sv = _linalg.svdvals(R)
    k = min(R.shape) - 1
    return sv[k] / sv[0]


def _match(za, oka, zb, okb, tol):
    """Candidates of ``za`` that ``zb`` reproduces (relative distance below ``tol``)."""
    za0 = jnp.where(oka, za, 0.0)
    zb0 = jnp.where(okb, zb, 0.0)
    dist = jnp.abs(za0[:, None] - zb0[None, :]) / (1.0 + jnp.abs(za0[:, None]))
    dist = jnp.where(okb[None, :], dist, jnp.inf)
    return oka & (jnp.min(dist, axis=1) < tol)


def _zeros_one(A, B, C, D, tol, rank_tol):
    rho = jax.lax.stop_gradient(1.0 + jnp.max(jnp.sum(jnp.abs(A), axis=1)))
    s1, s2 = 0.6180339887 * rho + 0.1, -1.4142135624 * rho - 0.3
    Bq, Cq, Dq = _square_down(B, C, D)
    z1, ok1 = _candidates(A, Bq, Cq, Dq, s1)
    z2, ok2 = _candidates(A, Bq, Cq, Dq, s2)
    valid = _match(z1, ok1, z2, ok2, tol)
    if B.shape[1] != C.shape[0]:
        # Non-square: the square-down adds zeros of its own, which depend on the combination
        # chosen; keep only candidates that a second, independent square-down also has and at
        # which the original Rosenbrock matrix is rank deficient.
        Bq2, Cq2, Dq2 = _square_down(B, C, D, seed=67890)
        z3, ok3 = _candidates(A, Bq2, Cq2, Dq2, s1)
        valid = valid & _match(z1, ok1, z3, ok3, tol)
        ratio = jax.vmap(lambda z: _rank_ratio(A, B, C, D, z))(
            jax.lax.stop_gradient(jnp.where(ok1, z1, 0.0))
        )
        valid = valid & (ratio < rank_tol)
    z1s = jnp.where(valid, z1, 0.0)
    zeros = jnp.where(valid, z1s, jnp.inf + 0j)
    # Order: finite zeros first, by real part (a fixed-shape, vmappable layout).
    key = jnp.where(valid, jnp.real(z1s), jnp.inf)
    order = jnp.argsort(jax.lax.stop_gradient(key), stable=True)
    return zeros[order], valid[order]


# Smallest 1-norm reciprocal condition number of the (balanced) C B for the fast path; below it a
# model goes through the general shift-and-invert algorithm.
FAST_RCOND = 1e-6


@jax.custom_batching.custom_vmap
def _any_member(flag):
    """``flag`` itself; under ``vmap``: whether it holds for any member, as one unbatched value (so
    a ``lax.cond`` on it really branches, once for the whole batch, instead of computing both
    branches and selecting)."""
    return flag


@_any_member.def_vmap
def _any_member_rule(axis_size, in_batched, flag):
    del axis_size
    # Through _any_member again, so that an enclosing vmap reduces over its axis too.
    return _any_member(jnp.any(flag, axis=0) if in_batched[0] else flag), False


def _small_inv(G):
    """Inverse of a small square matrix by Gauss-Jordan elimination with partial pivoting, in
    plain jnp (unrolled; no LAPACK call). Non-finite for a singular ``G``."""
    m = G.shape[0]
    M = jnp.concatenate([G, jnp.eye(m, dtype=G.dtype)], axis=1)
    rows = jnp.arange(m)
    for k in range(m):
        piv = k + jnp.argmax(jnp.abs(jax.lax.stop_gradient(M[k:, k])))
        perm = jnp.where(rows == k, piv, jnp.where(rows == piv, k, rows))
        M = M[perm]
        M = M.at[k].set(M[k] / M[k, k])
        f = jnp.where(rows == k, 0.0, M[:, k])
        M = M - f[:, None] * M[k][None, :]
    return M[:, m:]


def _kernel_basis(C):
    """Orthonormal basis (n x (n - p)) of ``ker C`` for a full-row-rank ``C`` (p x n): the
    trailing columns of Q in ``C^T = Q R``, from p Householder reflections in plain jnp."""
    p, n = C.shape
    X = C.T
    Q = jnp.eye(n, dtype=C.dtype)
    for k in range(p):
        x = X[k:, k]
        nx = jnp.sqrt(jnp.sum(x * x))
        alpha = jnp.where(x[0] >= 0.0, -nx, nx)
        v = jnp.zeros(n, dtype=C.dtype).at[k:].set(x.at[0].add(-alpha))
        v = v / jnp.sqrt(jnp.sum(v * v))
        X = X - 2.0 * v[:, None] * (v @ X)[None, :]
        Q = Q - 2.0 * (Q @ v)[:, None] * v[None, :]
    return Q[:, p:]


def _fast_ok(A, B, C, D):
    """Whether a square model can take the fast path: finite, ``D = 0`` and a well-conditioned
    ``C B``."""
    G = jax.lax.stop_gradient(C @ B)
    Ginv = _small_inv(G)
    norm1 = lambda M: jnp.max(jnp.sum(jnp.abs(M), axis=0))
    rcond = 1.0 / (norm1(G) * norm1(Ginv))
    finite = jnp.all(jnp.isfinite(Ginv)) & jnp.isfinite(rcond)
    finite = finite & jnp.all(jnp.isfinite(jax.lax.stop_gradient(A)))
    return jnp.all(jax.lax.stop_gradient(D) == 0.0) & finite & (rcond > FAST_RCOND)


def _zeros_fast(A, B, C, ok):
    """The ``n - m`` zeros of a square model with ``D = 0`` and invertible ``C B``: eigenvalues of
    the zero dynamics ``N^T (A - B (C B)^-1 C A) N`` (``N``: orthonormal basis of ``ker C``). Where
    ``ok`` is False the inputs are replaced by harmless ones (finite results, finite gradients;
    the caller discards them)."""
    n, m = B.shape
    if n == m:
        return jnp.full(n, jnp.inf + 0j), jnp.zeros(n, dtype=bool)
    A = jnp.where(ok, A, jnp.zeros_like(A))
    C = jnp.where(ok, C, jnp.eye(m, n, dtype=C.dtype))
    B = jnp.where(ok, B, jnp.eye(n, m, dtype=B.dtype))
    Ginv = _small_inv(C @ B)
    N = _kernel_basis(C)
    AN = A @ N
    Z = N.T @ (AN - B @ (Ginv @ (C @ AN)))
    z = _linalg.eigvals(Z)
    zeros = jnp.concatenate([z, jnp.full(m, jnp.inf + 0j)])
    valid = jnp.arange(n) < n - m
    return zeros, valid


def _sorted(zeros, valid):
    """Finite zeros first, by real part (a fixed-shape, vmappable layout)."""
    z0 = jnp.where(valid, zeros, 0.0)
    key = jnp.where(valid, jnp.real(z0), jnp.inf)
    order = jnp.argsort(jax.lax.stop_gradient(key), stable=True)
    return jnp.where(valid, z0, jnp.inf + 0j)[order], valid[order]


def _zeros_member(A, B, C, D, tol, rank_tol):
    """Zeros of one (balanced) model: the fast path where it applies, else :func:`_zeros_one`."""
    if B.shape[1] != C.shape[0]:
        return _zeros_one(A, B, C, D, tol, rank_tol)
    ok = _fast_ok(A, B, C, D)
    z_fast, v_fast = _sorted(*_zeros_fast(A, B, C, ok))

    def with_general(operands):
        A, B, C, D, z_fast, v_fast = operands
        z_gen, v_gen = _zeros_one(A, B, C, D, tol, rank_tol)
        return jnp.where(ok, z_fast, z_gen), jnp.where(ok, v_fast, v_gen)

    return jax.lax.cond(
        _any_member(~ok), with_general, lambda ops: (ops[4], ops[5]), (A, B, C, D, z_fast, v_fast)
    )


def transmission_zeros(lin: Linearization, *, tol: float = 1e-6, rank_tol: float = 1e-7):
    """Finite transmission zeros of ``lin``: ``(zeros, is_zero)`` arrays of length n (see
    :class:`PoleZero`). ``tol`` is the relative agreement required between the two shifts and
    ``rank_tol`` the relative smallest singular value of the Rosenbrock matrix at a zero (both for
    the general path; the fast path of the module notes needs neither)."""
    A, B, C, D = _balanced(lin)
    f = lambda A, B, C, D: _zeros_member(A, B, C, D, tol, rank_tol)
    for _ in range(A.ndim - 2):
        f = jax.vmap(f)
    return f(A, B, C, D)


@eqx.filter_jit
def poles_zeros(lin: Linearization, *, tol: float = 1e-6, rank_tol: float = 1e-7) -> PoleZero:
    """Poles (eigenvalues of A) and transmission zeros of a :class:`Linearization`.

    Works for one model or a batch (leading axes); vmappable and jittable. Zeros at the origin,
    repeated zeros and systems without finite zeros are handled; see the module notes for the
    method and the meaning of ``tol``/``rank_tol``.
    """
    if lin.A.ndim < 2:
        raise ValueError("poles_zeros needs a Linearization (A must be at least 2-D).")
    poles = _linalg.eigvals(lin.A)
    zeros, is_zero = transmission_zeros(lin, tol=tol, rank_tol=rank_tol)
    return PoleZero(poles=poles, zeros=zeros, is_zero=is_zero)
