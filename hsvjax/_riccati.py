"""Continuous algebraic Riccati equation in JAX, differentiable by implicit differentiation.

``care(A, B, Q, R)`` returns the stabilizing solution P of
``A^T P + P A - P B R^-1 B^T P + Q = 0``. The forward solve takes the stable invariant subspace
of the Hamiltonian matrix (``jnp.linalg.eig``) and polishes it with Newton–Kleinman steps; the
derivative comes from differentiating the equation itself (a closed-loop Lyapunov solve), so it
is exact and independent of how the forward solve got there. Sizes up to a few tens of states
(the Lyapunov solves use a Kronecker form). Every LAPACK call (eigenvectors, solves) runs one
matrix at a time under ``vmap`` (:mod:`hsvjax._linalg`: batched calls can deadlock XLA's CPU
thread pool), with the numbers of the plain ``jnp.linalg`` calls.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from . import _linalg


def solve_lyapunov(Ac, W):
    """Solve ``Ac^T X + X Ac + W = 0`` for X (Kronecker form, small n)."""
    n = Ac.shape[-1]
    eye = jnp.eye(n, dtype=Ac.dtype)
    # vec(Ac^T X) = (I kron Ac^T) vec X ; vec(X Ac) = (Ac^T kron I) vec X  (column-major vec)
    L = jnp.kron(eye, Ac.T) + jnp.kron(Ac.T, eye)
    x = _linalg.linear_solve(L, -W.T.reshape(-1))
    X = x.reshape(n, n).T
    return 0.5 * (X + X.T)


def _care_forward(A, B, Q, R):
    n = A.shape[-1]
    G = B @ _linalg.solve(R, B.T)
    H = jnp.block([[A, -G], [-Q, -A.T]])
    w, V = _linalg.eig(H)
    order = jnp.argsort(jnp.real(w))
    Vs = V[:, order[:n]]
    P = jnp.real(_linalg.solve(Vs[:n].T, Vs[n:].T).T)  # V2 V1^-1
    P = 0.5 * (P + P.T)
    for _ in range(3):  # Newton–Kleinman polish
        K = _linalg.solve(R, B.T @ P)
        Ac = A - B @ K
        P = solve_lyapunov(Ac, Q + K.T @ R @ K)
    return P


@jax.custom_jvp
def care(A, B, Q, R):
    """Stabilizing solution of the continuous algebraic Riccati equation (see module notes)."""
    return _care_forward(A, B, Q, R)


@care.defjvp
def _care_jvp(primals, tangents):
    A, B, Q, R = primals
    dA, dB, dQ, dR = tangents
    P = care(A, B, Q, R)
    Rinv_Bt = _linalg.solve(R, B.T)
    Ac = A - B @ (Rinv_Bt @ P)
    dG = dB @ Rinv_Bt + Rinv_Bt.T @ dB.T - Rinv_Bt.T @ dR @ Rinv_Bt
    W = dA.T @ P + P @ dA - P @ dG @ P + dQ
    dP = solve_lyapunov(Ac, 0.5 * (W + W.T))
    return P, dP


@jax.jit
def lqr(A, B, Q, R):
    """LQR gain ``K = R^-1 B^T P`` (u = -K x) and the Riccati solution P."""
    A, B, Q, R = (jnp.asarray(M, dtype=float) for M in (A, B, Q, R))
    P = care(A, B, Q, R)
    return _linalg.solve(R, B.T @ P), P
