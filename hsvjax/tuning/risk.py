"""Risk measures: how a cost over an ensemble of vehicles is aggregated into one number.

Each is an equinox Module called on the per-member costs: :class:`Mean`, :class:`CVaR` (the mean of
the worst ``1 - beta`` share), :class:`PowerMean` (a smooth blend of the mean and the worst) and
:class:`WorstCase`. Pass one as ``risk=`` to
:class:`hsvjax.tuning.Ensemble` (or to a tuning goal); write your own by subclassing
:class:`AbstractRisk`.
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax
import jax.numpy as jnp

__all__ = ["AbstractRisk", "Mean", "CVaR", "PowerMean", "WorstCase", "cvar"]


class AbstractRisk(eqx.Module):
    """Aggregates per-member costs (larger is worse) into one number."""

    @abc.abstractmethod
    def __call__(self, costs): ...


class Mean(AbstractRisk):
    """The mean over the ensemble."""

    def __call__(self, costs):
        return jnp.mean(costs)


class CVaR(AbstractRisk):
    """Conditional value at risk at level ``beta`` (:func:`cvar`): the mean of the worst
    ``1 - beta`` share of the members. ``beta`` is an array (changing it does not recompile)."""

    beta: jax.Array

    def __init__(self, beta=0.9):
        self.beta = jnp.asarray(beta, dtype=float)

    def __check_init__(self):
        if not isinstance(self.beta, jax.core.Tracer) and not 0.0 <= float(self.beta) < 1.0:
            raise ValueError(f"CVaR: beta must be in [0, 1), got {float(self.beta)}.")

    def __call__(self, costs):
        return _cvar(jnp.asarray(costs), self.beta)


class PowerMean(AbstractRisk):
    """The power mean ``(mean(c ** p)) ** (1 / p)`` of non-negative costs: the mean at ``p = 1``,
    tending to the largest cost as ``p`` grows, smooth in every cost (unlike :class:`WorstCase`
    or :class:`CVaR`), so every member keeps a gradient while the worst ones weigh most. For
    costs that are ratios to a reference (e.g. each envelope run's error over the starting
    schedule's), ``p`` of 3-5 makes an optimiser improve the runs it helps least instead of
    trading them for large gains elsewhere. Costs must be >= 0 (a negative one is an error in
    the cost, and makes the result NaN). ``p`` is an array, not a compile-time constant: an
    objective whose ``p`` changes (a continuation from the mean towards the worst run) runs the
    same compiled gradient."""

    p: jax.Array = eqx.field(default=4.0, converter=lambda x: jnp.asarray(x, dtype=float))

    def __check_init__(self):
        try:
            p = float(self.p)
        except (TypeError, jax.errors.ConcretizationTypeError):
            return  # traced: not read here
        if not (p >= 1.0):
            raise ValueError(f"PowerMean: p must be >= 1 (1 is the mean), got {p}.")

    def __call__(self, costs):
        c = jnp.asarray(costs)
        # scaled by the largest cost: no overflow for large p; the largest's own derivative flows
        m = jnp.max(jax.lax.stop_gradient(c))
        m = jnp.where(m > 0, m, 1.0)
        return m * jnp.mean((c / m) ** self.p) ** (1.0 / self.p)


class WorstCase(AbstractRisk):
    """The largest cost over the ensemble (the worst member)."""

    def __call__(self, costs):
        return jnp.max(costs)


def cvar(costs, beta: float = 0.9):
    """Conditional value at risk at level ``beta``: the mean of the worst ``(1 - beta)`` share of
    ``costs``, in the Rockafellar–Uryasev form ``t + E[max(0, c - t)] / (1 - beta)`` with ``t`` the
    ``beta``-quantile (the minimiser over t; held fixed under differentiation, which gives the exact
    (sub)gradient: the mean of the tail members' gradients)."""
    if not 0.0 <= beta < 1.0:
        raise ValueError(f"cvar: beta must be in [0, 1), got {beta}.")
    return _cvar(jnp.asarray(costs), jnp.asarray(beta, dtype=float))


def _cvar(costs, beta):
    t = jax.lax.stop_gradient(jnp.quantile(costs, beta))
    return t + jnp.mean(jax.nn.relu(costs - t)) / (1.0 - beta)
