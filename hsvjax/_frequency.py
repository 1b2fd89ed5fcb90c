"""Frequency response and singular values of linear models (the loop transfers of a controller on
the plant, built on these, are in :mod:`hsvjax._loops`).

* :func:`frequency_response` — ``H(jw) = C (jw I - A)^-1 B + D`` of a :class:`hsvjax.Linearization`
  (one model or a batch: leading axes on ``A``..``D``), by one complex linear solve per frequency,
  vmapped over the frequencies and over the batch; differentiable in the model and in ``omega``.
* :func:`singular_values` — the singular values of ``H(jw)`` (sigma plot).

Every LAPACK call (the complex solves, singular values) runs one matrix at a time under ``vmap``
(:mod:`hsvjax._linalg`: batched calls can deadlock XLA's CPU thread pool), with the numbers of
the unbatched calls.

Units: rad/s for frequencies; the models' own units for the gains (ft, ft/s, rad, fuel ratio).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _linalg

__all__ = [
    "FrequencyResponse",
    "default_frequencies",
    "frequency_response",
    "singular_values",
]


class FrequencyResponse(eqx.Module):
    """``response[..., k, i, j]``: the complex gain from input ``j`` to output ``i`` at
    ``omega[k]`` (rad/s); leading axes are the batch of models. ``magnitude``, ``phase`` (rad,
    unwrapped along frequency) and ``db`` are derived."""

    omega: jax.Array
    response: jax.Array
    input_names: tuple = eqx.field(static=True, default=())
    output_names: tuple = eqx.field(static=True, default=())

    @property
    def magnitude(self):
        return jnp.abs(self.response)

    @property
    def db(self):
        return 20.0 * jnp.log10(jnp.abs(self.response))

    @property
    def phase(self):
        return jnp.unwrap(jnp.angle(self.response), axis=-3)


def _batched(fn, n_core):
    """Vectorize ``fn(A, B, C, D, *rest)`` over the leading axes of ``A`` (``n_core`` = 2)."""

    def wrapped(A, B, C, D, *rest):
        f = fn
        for _ in range(A.ndim - n_core):
            f = jax.vmap(f, in_axes=(0, 0, 0, 0) + (None,) * len(rest))
        return f(A, B, C, D, *rest)

    return wrapped


def _state_scale(sys):
    """Typical state magnitudes of a model (1 where none is known)."""
    scales = getattr(sys, "scales", None)
    sx = scales()[0] if callable(scales) else None
    n = jnp.shape(sys.A)[-1]
    if n == 0 or sx is None or jnp.ndim(sx) < 1 or jnp.shape(sx)[-1] != n:
        return jnp.ones(n)
    sx = jnp.asarray(sx, dtype=float)
    return sx.reshape(-1, n)[0]  # one balancing for a whole batch (the first member's)


def _response_core(A, B, C, D, sx, omega):
    # balance by the typical state magnitudes (a similarity, so H is unchanged)
    A = A * (sx[None, :] / sx[:, None])
    B = B / sx[:, None]
    C = C * sx[None, :]
    n = A.shape[-1]
    eye = jnp.eye(n, dtype=complex)

    def one(w):
        X = _linalg.solve(1j * w * eye - A, B.astype(complex))
        return C @ X + D

    return jax.vmap(one)(omega)


def _as_linear(sys, what="frequency_response"):
    for name in ("A", "B", "C", "D"):
        if not hasattr(sys, name):
            raise TypeError(
                f"{what}: expected an hsvjax.Linearization (A, B, C, D), got {type(sys).__name__}."
            )
    A = jnp.asarray(sys.A)
    if A.ndim < 2 or A.shape[-1] != A.shape[-2]:
        raise ValueError(
            f"{what}: A must be square (n, n) with optional leading batch axes, got "
            f"shape {A.shape}."
        )
    return A, jnp.asarray(sys.B), jnp.asarray(sys.C), jnp.asarray(sys.D)


def default_frequencies(sys, n: int = 1000, *, decades: float = 2.0):
    """A log-spaced grid (rad/s, numpy) from ``10**-decades`` times the slowest non-zero pole
    magnitude to ``10**decades`` times the fastest (python-control's default range rule, wider),
    over every member of a batch. Needs concrete matrices."""
    A = np.asarray(sys.A).reshape((-1,) + np.shape(sys.A)[-2:])
    mags = np.concatenate([np.abs(np.linalg.eigvals(a)) for a in A])
    mags = mags[np.isfinite(mags) & (mags > 1e-8)]
    lo, hi = (mags.min(), mags.max()) if mags.size else (1.0, 1.0)
    return np.logspace(np.log10(lo) - decades, np.log10(hi) + decades, int(n))


def frequency_response(sys, omega) -> FrequencyResponse:
    """Frequency response ``C (jw I - A)^-1 B + D`` of a linear model.

    Arguments:
        sys: an :class:`hsvjax.Linearization` (or a :class:`LoopTransfer` or closed-loop
            linearization), one model or a batch (leading axes on the matrices).
        omega: frequencies (rad/s), a 1-D array (see :func:`default_frequencies`).

    Returns a :class:`FrequencyResponse` with ``response`` of shape ``(*batch, len(omega), p, m)``.
    Solved with the states balanced by their typical magnitudes; differentiable and vmappable.
    Raises ``ValueError`` for a non-square ``A`` or a non-1-D ``omega``.
    """
    A, B, C, D = _as_linear(sys)
    omega = jnp.asarray(omega, dtype=float)
    if omega.ndim != 1:
        raise ValueError(
            f"frequency_response: omega must be a 1-D array of rad/s, got shape {omega.shape}."
        )
    sx = _state_scale(sys)
    H = _batched(lambda a, b, c, d, w: _response_core(a, b, c, d, sx, w), 2)(A, B, C, D, omega)
    return FrequencyResponse(
        omega=omega,
        response=H,
        input_names=tuple(getattr(sys, "input_names", ())),
        output_names=tuple(getattr(sys, "output_names", ())),
    )


def evaluate(sys, s):
    """The transfer matrix at one complex point ``s`` (``(p, m)``, one unbatched model)."""
    A, B, C, D = _as_linear(sys, "evaluate")
    sx = _state_scale(sys)
    A = A * (sx[None, :] / sx[:, None])
    X = _linalg.solve(s * jnp.eye(A.shape[-1]) - A, (B / sx[:, None]).astype(complex))
    return (C * sx[None, :]) @ X + D


def singular_values(sys, omega):
    """Singular values of ``H(jw)``, shape ``(*batch, len(omega), min(p, m))``, descending."""
    H = frequency_response(sys, omega).response
    return _linalg.singular_values(H)
