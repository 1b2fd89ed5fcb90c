"""Small helpers shared by several test files."""

import equinox as eqx
import jax
import jax.numpy as jnp

import hsvjax as hj


def perturbed(veh, key, n, rel=0.05):
    """``n`` vehicles with m, Iyy, CM_alpha and CL_de scaled by independent uniform factors in
    ``1 ± rel`` (a list, for per-member comparisons against a vmapped batch)."""
    ks = jax.random.split(key, 4)
    f = [1.0 + rel * jax.random.uniform(k, (n,), minval=-1.0, maxval=1.0) for k in ks]
    return [
        eqx.tree_at(
            lambda v: (v.m, v.Iyy, v.CM_alpha, v.CL_de),
            veh,
            (veh.m * f[0][i], veh.Iyy * f[1][i], veh.CM_alpha * f[2][i], veh.CL_de * f[3][i]),
        )
        for i in range(n)
    ]


def make_lin(A, B, C, D=None):
    """A Linearization of a hand-made system (states x1.., inputs u1.., outputs y1..: unit
    scales); traceable, so it works inside ``jax.grad`` and ``vmap``."""
    A, B, C = (jnp.atleast_2d(jnp.asarray(a, dtype=float)) for a in (A, B, C))
    n, m, p = A.shape[0], B.shape[1], C.shape[0]
    D = jnp.zeros((p, m)) if D is None else jnp.atleast_2d(jnp.asarray(D, dtype=float))
    return hj.Linearization(
        A=A,
        B=B,
        C=C,
        D=D,
        state_names=tuple(f"x{i + 1}" for i in range(n)),
        input_names=tuple(f"u{i + 1}" for i in range(m)),
        output_names=tuple(f"y{i + 1}" for i in range(p)),
        x0=jnp.zeros(n),
        u0=jnp.zeros(m),
    )
