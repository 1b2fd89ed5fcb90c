"""Modes of a linear model: natural frequency and damping ratio of every mode (python-control's
``damp``), and the modes dominated by the flexible states."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _linalg
from ._frequency import (
    _state_scale,
)

__all__ = ["Modes", "modal_damping", "flexible_mode_damping"]


class Modes(eqx.Module):
    """Modes of a state matrix: ``poles`` (complex), natural frequencies ``wn`` (rad/s) and
    damping ratios ``zeta``, sorted by ``wn`` (python-control's ``damp``)."""

    poles: jax.Array
    wn: jax.Array
    zeta: jax.Array


def _modes_core(A):
    p = _linalg.eigvals(A)  # one LAPACK call per member under vmap
    wn = jnp.abs(p)
    zeta = -jnp.real(p) / jnp.where(wn == 0, 1.0, wn)
    zeta = jnp.where(wn == 0, -1.0, zeta)
    order = jnp.lexsort((jax.lax.stop_gradient(jnp.imag(p)), jax.lax.stop_gradient(wn)))
    return Modes(poles=p[order], wn=wn[order], zeta=zeta[order])


def modal_damping(sys) -> Modes:
    """Natural frequency ``|p|`` (rad/s) and damping ratio ``-Re p / |p|`` of every eigenvalue
    ``p`` of ``sys.A`` (a :class:`hsvjax.Linearization`, e.g. :func:`hsvjax.feedback` of a loop
    for the closed-loop modes; or a bare matrix), sorted by frequency as python-control's
    ``damp``; a pole at 0 gets ``zeta = -1``. Differentiable (simple eigenvalues)."""
    A = jnp.asarray(sys.A if hasattr(sys, "A") else sys)
    f = _modes_core
    for _ in range(A.ndim - 2):
        f = jax.vmap(f)
    return f(A)


def flexible_mode_damping(sys, n_modes: int | None = None) -> Modes:
    """The modes of ``sys.A`` dominated by the flexible states (names ``eta<i>``,
    ``eta_dot<i>``): of the eigenvalues with positive imaginary part, the ``n_modes`` (default:
    the number of ``eta`` states) whose right eigenvectors (states balanced by their typical
    magnitudes) put the largest share of their energy on the flexible states, sorted by
    frequency. The selection has no derivative; the eigenvalues are differentiated exactly
    (first-order perturbation ``dp_i = w_i^T dA v_i``). Raises ``ValueError`` when the model has
    no flexible states."""
    names = tuple(sys.state_names)
    flex = np.array([n.startswith("eta") for n in names])
    if not flex.any():
        raise ValueError("flexible_mode_damping: the model has no flexible states (eta<i>).")
    n_modes = (
        int(np.sum([n.startswith("eta") and not n.startswith("eta_dot") for n in names]))
        if n_modes is None
        else int(n_modes)
    )
    sx = _state_scale(sys)
    flex_j = jnp.asarray(flex)

    def core(A):
        As = A * (sx[None, :] / sx[:, None])
        A0 = jax.lax.stop_gradient(As)
        w0, V = _linalg.eig(A0)
        W = _linalg.inv(V)
        dA = (As - A0).astype(complex)
        p = w0 + jnp.einsum("ij,jk,ki->i", W, dA, V)
        share = jnp.sum(jnp.abs(V) ** 2 * flex_j[:, None], axis=0) / jnp.sum(
            jnp.abs(V) ** 2, axis=0
        )
        share = jnp.where(jnp.imag(w0) > 1e-9 * (1.0 + jnp.abs(w0)), share, -1.0)
        idx = jnp.argsort(-share)[:n_modes]
        idx = idx[jnp.argsort(jnp.abs(w0[idx]))]
        pk = p[idx]
        wn = jnp.abs(pk)
        return Modes(poles=pk, wn=wn, zeta=-jnp.real(pk) / wn)

    A = jnp.asarray(sys.A)
    f = core
    for _ in range(A.ndim - 2):
        f = jax.vmap(f)
    return f(A)
