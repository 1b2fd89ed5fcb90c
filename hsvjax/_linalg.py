"""LAPACK calls that run one matrix at a time under ``vmap`` (a workaround for a jaxlib deadlock).

Why: on the CPU, jaxlib 0.10 splits a *batched* LAPACK custom call (``getrf``, ``geev``, ``gesdd``,
``trsm``, ...) whose work is large enough (about ``batch * n^3 >= 2e5``) into chunks, schedules the
chunks on XLA's intra-op thread pool and blocks the calling pool thread until they are done. When
as many such calls run at the same time as the pool has threads (XLA runs independent operations
of a compiled program concurrently; the pool has one thread per core), every pool thread waits for
chunks that no thread is left to run: the program hangs at 0 % CPU. On a 2-core machine two
independent batched solves are enough, e.g. the two shifted Rosenbrock solves of
:func:`hsvjax.poles_zeros` under ``jit(vmap(...))`` over 1000 vehicles.

The functions here run the LAPACK routine once per member under ``vmap``
(``jax.custom_batching.sequential_vmap``: a loop of unbatched calls). An unbatched call never
leaves its thread, so concurrency is harmless. Each member gets exactly the same LAPACK routine as
before, so the numbers are unchanged. The derivatives are written with products only (the LAPACK
factorisations are evaluated on the primal values), so forward and reverse mode work and add no
batched LAPACK call of their own.

Users: :func:`solve`, :func:`inv`, :func:`eigvals`, :func:`svdvals` (no derivative),
:func:`singular_values` and :func:`lstsq` (differentiable), :data:`eig` (no derivative: for
forward solves such as the Riccati solver's), :func:`linear_solve` (transposable in the
right-hand side, for solves inside a ``custom_jvp`` rule), and :class:`LU`, a lineax solver for
optimistix's Newton steps and implicit derivatives (trim). :func:`inv` and
:func:`singular_values` also take arrays with leading axes (each matrix its own call).
"""

from __future__ import annotations

from typing import Any

import equinox.internal as eqxi
import jax
import jax.numpy as jnp
import jax.scipy as jsp
import lineax as lx
from jax.flatten_util import ravel_pytree

_per_member = jax.custom_batching.sequential_vmap

_solve_raw = _per_member(jnp.linalg.solve)
_inv_raw = _per_member(jnp.linalg.inv)
_eigvals_raw = _per_member(jnp.linalg.eigvals)
_eig_raw = _per_member(jnp.linalg.eig)
_svdvals_raw = _per_member(lambda a: jnp.linalg.svd(a, compute_uv=False))
_svd_raw = _per_member(lambda a: jnp.linalg.svd(a, full_matrices=False))
_lstsq_raw = _per_member(lambda a, b: jnp.linalg.lstsq(a, b)[0])
_lu_factor_raw = _per_member(lambda a: jsp.linalg.lu_factor(a))


def _lu_solve_with(trans):
    return _per_member(lambda lu, piv, b: jsp.linalg.lu_solve((lu, piv), b, trans=trans))


_lu_solve_raw = {t: _lu_solve_with(t) for t in (0, 1)}

#: ``jnp.linalg.eig(a)`` (eigenvalues and right eigenvectors), one LAPACK call per member; no
#: derivative rule (for forward solves whose derivative is written separately, e.g. a
#: ``custom_jvp``'s primal).
eig = _eig_raw


def _each_matrix(f, a):
    """``f`` of every matrix of ``a`` (its last two axes): leading axes are vmapped, so that even
    an array batch (no ``vmap`` around) reaches LAPACK one matrix at a time."""
    for _ in range(a.ndim - 2):
        f = jax.vmap(f)
    return f(a)


def inv(a):
    """``jnp.linalg.inv(a)`` (leading axes allowed), one LAPACK call per matrix."""
    return _each_matrix(_inv, a)


@jax.custom_jvp
def _inv(a):
    return _inv_raw(a)


@_inv.defjvp
def _inv_jvp(primals, tangents):
    (a,), (da,) = primals, tangents
    ai = _inv(a)
    return ai, -ai @ da @ ai


@jax.custom_jvp
def solve(a, b):
    """``jnp.linalg.solve(a, b)`` for a square ``a`` and a 2-D ``b``, one LAPACK call per member."""
    return _solve_raw(a, b)


@solve.defjvp
def _solve_jvp(primals, tangents):
    a, b = primals
    da, db = tangents
    # the rule calls the wrapped functions, not the raw per-member calls: a derivative of this
    # rule (second order, e.g. a margin's crossover found by implicit differentiation, then
    # differentiated in the gains) again meets only these rules and matrix products
    x = solve(a, b)
    return x, inv(a) @ (db - da @ x)


def linear_solve(a, b):
    """``jnp.linalg.solve(a, b)`` for a square ``a``, one LAPACK call per member, as
    ``jax.lax.custom_linear_solve``: linear and transposable in ``b``, so reverse mode works where
    ``b`` is itself a tangent (e.g. a solve inside a ``custom_jvp`` rule, which :func:`solve`'s
    rule does not allow); derivatives in ``a`` through ``a @ x``."""
    return jax.lax.custom_linear_solve(
        lambda x: a @ x,
        b,
        solve=lambda _, r: _solve_raw(a, r),
        transpose_solve=lambda _, r: _solve_raw(a.T, r),
    )


@jax.custom_jvp
def eigvals(a):
    """``jnp.linalg.eigvals(a)`` of a square ``a``, one LAPACK call per member."""
    return _eigvals_raw(a)


@eigvals.defjvp
def _eigvals_jvp(primals, tangents):
    (a,), (da,) = primals, tangents
    # As jax's own rule: eigenvalues from the decomposition with eigenvectors, d(lambda_i) =
    # (V^-1 dA V)_ii (simple eigenvalues).
    w, v = _eig_raw(a)
    dw = jnp.sum(_inv_raw(v) * (da.astype(v.dtype) @ v).T, axis=-1)
    return w, dw


def svdvals(a):
    """Singular values of ``a`` (no derivative: used for decisions), one LAPACK call per member."""
    return _svdvals_raw(jax.lax.stop_gradient(a))


def singular_values(a):
    """``jnp.linalg.svd(a, compute_uv=False)`` (descending; leading axes allowed), one LAPACK call
    per matrix, with the derivative of simple singular values, ``d(s_i) = Re(u_i^H da v_i)``."""
    return _each_matrix(_singular_values, a)


@jax.custom_jvp
def _singular_values(a):
    return _svdvals_raw(a)


@_singular_values.defjvp
def _singular_values_jvp(primals, tangents):
    (a,), (da,) = primals, tangents
    u, _, vh = _svd_raw(a)
    s = _singular_values(a)
    # v_i = conj(vh[i]): u_i^H da v_i = sum_jk conj(u[j, i]) da[j, k] conj(vh[i, k])
    ds = jnp.real(jnp.einsum("ji,jk,ik->i", jnp.conj(u), da.astype(u.dtype), jnp.conj(vh)))
    return s, ds


@jax.custom_jvp
def lstsq(a, b):
    """``jnp.linalg.lstsq(a, b)[0]`` (the minimum-norm least-squares solution, LAPACK's default
    cut-off), one LAPACK call per member. Derivative: that of ``pinv(a) @ b`` at constant rank
    (Golub and Pereyra), from products and one more per-member pseudo-inverse."""
    return _lstsq_raw(a, b)


@lstsq.defjvp
def _lstsq_jvp(primals, tangents):
    a, b = primals
    da, db = tangents
    x = lstsq(a, b)
    ap = lstsq(a, jnp.eye(a.shape[0], dtype=a.dtype))  # pinv(a), with the same cut-off
    # d(pinv(a)) b + pinv(a) db, with d(pinv) = -P da P + P P^T da^T (I - a P) + (I - P a) da^T P^T P
    r = b - a @ x  # the residual (zero for a consistent system)
    proj = jnp.eye(a.shape[1], dtype=a.dtype) - ap @ a  # onto the null space of a
    dx = ap @ (db - da @ x) + ap @ (ap.T @ (da.T @ r)) + proj @ (da.T @ (ap.T @ x))
    return x, dx


class LU(lx.AbstractLinearSolver):
    """lineax's ``LU`` solver (``jax.scipy.linalg.lu_factor`` / ``lu_solve``, so the same numbers)
    with one LAPACK call per member under ``vmap``: pass it to ``optimistix.Newton(...,
    linear_solver=LU())`` and ``optimistix.ImplicitAdjoint(linear_solver=LU())``. Square,
    nonsingular operators only (as lineax's)."""

    def init(self, operator, options: dict[str, Any]):
        del options
        if operator.in_size() != operator.out_size():
            raise ValueError("`LU` may only be used for linear solves with square matrices")
        lu, piv = _lu_factor_raw(operator.as_matrix())
        structures = eqxi.Static((operator.in_structure(), operator.out_structure()))
        return (lu, piv), structures, eqxi.Static(False)

    def compute(self, state, vector, options: dict[str, Any]):
        del options
        (lu, piv), structures, transpose = state
        in_structure, out_structure = structures.value
        if transpose.value:
            in_structure, out_structure = out_structure, in_structure
        flat, _ = ravel_pytree(vector)
        x = _lu_solve_raw[1 if transpose.value else 0](lu, piv, flat)
        _, unravel = ravel_pytree(
            jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), in_structure)
        )
        return unravel(x), lx.RESULTS.successful, {}

    def transpose(self, state, options: dict[str, Any]):
        lu_piv, structures, transpose = state
        return (lu_piv, structures, eqxi.Static(not transpose.value)), {}

    def conj(self, state, options: dict[str, Any]):
        (lu, piv), structures, transpose = state
        return ((lu.conj(), piv), structures, transpose), {}

    def assume_full_rank(self):
        return True

    # lineax before 0.0.6 asks these instead of assume_full_rank (square, nonsingular: neither)
    def allow_dependent_columns(self, operator):
        return False

    def allow_dependent_rows(self, operator):
        return False
