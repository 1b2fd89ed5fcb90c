"""Anti-windup for controllers with error integrators (``u = ... - K_i z``, ``dz/dt = y - r``).

When a command is beyond its actuator's limit, the plant receives the limit, the tracking error
stays, and the error integrators keep growing ("wind up"); once the error changes sign they must
unwind through the limit again, which gives the long overshoots and, on this vehicle, the
departures of an LQI riding the fuel-ratio limit in a speed step.

:class:`BackCalculation` feeds the difference between the saturated and the unsaturated command
back into the integrators (Åström and Hägglund's back-calculation, in its multivariable form): with
``K_i`` the integral gains (m commands, p integrators),

``dz/dt = (y - r) - gain * K_i^+ (sat(u) - u)``,  ``K_i^+ = (K_i' K_i + eps I)^-1 K_i'``,

so that the integrators' part of the command moves as ``du/dt = gain * P (sat(u) - u)`` (``P`` the
projection onto the range of ``K_i``; the identity for a square invertible ``K_i``): a saturated
command relaxes to its limit with the time constant ``1 / gain``, and within the limits the term is
zero. ``sat`` is the controller's model of the actuator limits: the C-infinity clip of
:func:`hsvjax.smooth_clip`, sharper than the plant's ``saturation="smooth"`` clip (sharpness 50
against 20, so that it leaks less than 1e-9 of the range a fifth of the range inside the limits),
so the term is differentiable in the gains and in ``gain``. The limits are the controller's, given at
construction; they need not be the plant's (e.g. the operating limits of an envelope).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from .._dynamics import smooth_clip

__all__ = ["BackCalculation"]


class BackCalculation(eqx.Module):
    """Back-calculation anti-windup (module notes). ``gain`` (1/s, >= 0; 0 switches it off): the
    rate at which a saturated command relaxes to its limit. ``lower``, ``upper`` (m,): the limits of
    the commands in the controller's input order (e.g. ``(Phi_c, delta_e_c)``, rad for angles).
    ``sharpness``: of the smooth clip (:func:`hsvjax.smooth_clip`)."""

    gain: jax.Array = eqx.field(converter=lambda x: jnp.asarray(x, dtype=float))
    lower: jax.Array = eqx.field(converter=lambda x: jnp.asarray(x, dtype=float))
    upper: jax.Array = eqx.field(converter=lambda x: jnp.asarray(x, dtype=float))
    sharpness: float = eqx.field(static=True, default=50.0)

    def __check_init__(self):
        if self.lower.ndim != 1 or self.lower.shape != self.upper.shape:
            raise ValueError(
                "BackCalculation: lower and upper need one limit per command, as 1-D arrays of the "
                f"same length; got shapes {self.lower.shape} and {self.upper.shape}."
            )
        if self.gain.ndim != 0:
            raise ValueError(
                f"BackCalculation: gain must be a scalar (1/s), got {self.gain.shape}."
            )
        try:
            ok = bool(jnp.all(self.lower < self.upper)) and bool(self.gain >= 0)
        except jax.errors.ConcretizationTypeError:  # traced (under jit/vmap): not checked here
            return
        if not ok:
            raise ValueError(
                f"BackCalculation: need gain >= 0 and lower < upper; got gain {float(self.gain)}, "
                f"lower {self.lower.tolist()}, upper {self.upper.tolist()}."
            )

    def saturate(self, u):
        """The controller's model of the actuator limits applied to the commands ``u`` (m,)."""
        return smooth_clip(u, self.lower, self.upper, self.sharpness)

    def correction(self, K_i, u):
        """The back-calculation term ``-gain K_i^+ (sat(u) - u)`` (p,) added to ``dz/dt``, for the
        integral gains ``K_i`` (m, p) and the unsaturated commands ``u`` (m,)."""
        if K_i.shape[0] != self.lower.shape[0]:
            raise ValueError(
                f"BackCalculation: limits for {self.lower.shape[0]} commands, the controller has "
                f"{K_i.shape[0]}."
            )
        p = K_i.shape[1]
        G = K_i.T @ K_i
        eps = 1e-9 * jnp.trace(G) / p + 1e-300
        rhs = K_i.T @ (self.saturate(u) - u)
        return -self.gain * _spd_solve(G + eps * jnp.eye(p, dtype=G.dtype), rhs)


def _spd_solve(G, b):
    """``G^-1 b`` for a small symmetric positive definite ``G`` by an unrolled Cholesky
    factorisation: element-wise operations only, so a solver loop that calls it in its vector
    field stays free of LAPACK calls (and compiles to one native function under
    :func:`hsvjax.prefer_native_loops`)."""
    p = G.shape[0]
    L = [[None] * p for _ in range(p)]
    for i in range(p):
        for j in range(i + 1):
            s = G[i, j] - sum((L[i][k] * L[j][k] for k in range(j)), start=0.0)
            L[i][j] = jnp.sqrt(s) if i == j else s / L[j][j]
    y = []
    for i in range(p):
        y.append((b[i] - sum((L[i][k] * y[k] for k in range(i)), start=0.0)) / L[i][i])
    x = [None] * p
    for i in reversed(range(p)):
        x[i] = (y[i] - sum((L[k][i] * x[k] for k in range(i + 1, p)), start=0.0)) / L[i][i]
    return jnp.stack(x)
