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
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

_per_member = jax.custom_batching.sequential_vmap

_solve_raw = _per_member(jnp.linalg.solve)
_inv_raw = _per_member(jnp.linalg.inv)
_eigvals_raw = _per_member(jnp.linalg.eigvals)
_eig_raw = _per_member(jnp.linalg.eig)
_svdvals_raw = _per_member(lambda a: jnp.linalg.svd(a, compute_uv=False))


@jax.custom_jvp
def inv(a):
    """``jnp.linalg.inv(a)``, one LAPACK call per member."""
    return _inv_raw(a)


@inv.defjvp
def _inv_jvp(primals, tangents):
    (a,), (da,) = primals, tangents
    ai = inv(a)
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
