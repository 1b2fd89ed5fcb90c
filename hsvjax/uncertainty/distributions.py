"""Scalar distributions of the uncertain inputs (each draw float64, from an explicit key)."""

from __future__ import annotations

import abc
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["Distribution", "Normal", "Uniform", "LogNormal"]


def _f64(x):
    return jnp.asarray(x, dtype=jnp.float64)


class Distribution(eqx.Module):
    """A scalar distribution: ``sample(key)`` returns one float64 draw; ``center`` its nominal.
    Abstract: :class:`Normal`, :class:`Uniform` and :class:`LogNormal` are the final ones (subclass
    it with both for another)."""

    @abc.abstractmethod
    def sample(self, key):
        """One float64 draw from the key."""

    @property
    @abc.abstractmethod
    def center(self) -> float:
        """The nominal value (mean, midpoint or median)."""

    def ppf(self, u):
        """The inverse CDF at ``u`` in (0, 1): how a quasi-random sampler
        (:mod:`hsvjax.uncertainty.samplers`) maps its points. Define it in your own distribution to
        draw it with one."""
        raise TypeError(
            f"{type(self).__name__} has no inverse CDF: define ppf(u) to draw it with a "
            "quasi-random sampler (Sobol, LatinHypercube), or sample with MonteCarlo()."
        )

    def scaled(self, sigma) -> Distribution:
        """The same distribution with another relative standard deviation (normals only)."""
        return self

    def describe(self) -> dict:
        d = {"type": type(self).__name__}
        for k in self.__dataclass_fields__:
            d[k] = float(np.asarray(getattr(self, k)))
        return d


class Normal(Distribution):
    """Normal with ``mean`` and standard deviation ``sigma * |mean|`` (``sigma`` is relative to the
    mean: 0.02 = "2 % of nominal"), optionally truncated to ``mean ± truncate`` standard deviations
    (use it when the value must stay physical, e.g. a positive scale factor)."""

    mean: jax.Array = eqx.field(default=1.0, converter=_f64)
    sigma: jax.Array = eqx.field(default=0.02, converter=_f64)
    truncate: float = eqx.field(static=True, default=math.inf)

    def __check_init__(self):
        if not np.all(np.asarray(self.sigma) >= 0):
            raise ValueError(
                f"Normal: sigma must be >= 0 (relative to the mean), got {self.sigma}."
            )
        if not self.truncate > 0:
            raise ValueError(
                f"Normal: truncate is a number of standard deviations > 0, got {self.truncate}."
            )

    def sample(self, key):
        if math.isinf(self.truncate):
            z = jax.random.normal(key, dtype=jnp.float64)
        else:
            z = jax.random.truncated_normal(key, -self.truncate, self.truncate, dtype=jnp.float64)
        return self.mean + self.sigma * abs(self.mean) * z

    def ppf(self, u):
        if math.isinf(self.truncate):
            z = jax.scipy.special.ndtri(u)
        else:
            lo = jax.scipy.special.ndtr(-self.truncate)
            z = jax.scipy.special.ndtri(lo + u * (1.0 - 2.0 * lo))
        return self.mean + self.sigma * abs(self.mean) * z

    @property
    def center(self):
        return self.mean

    def scaled(self, sigma):
        return Normal(self.mean, sigma, self.truncate)


class Uniform(Distribution):
    """Uniform on ``[low, high]``."""

    low: jax.Array = eqx.field(default=0.0, converter=_f64)
    high: jax.Array = eqx.field(default=1.0, converter=_f64)

    def __check_init__(self):
        if not np.all(np.asarray(self.low) < np.asarray(self.high)):
            raise ValueError(f"Uniform: low ({self.low}) must be below high ({self.high}).")

    def sample(self, key):
        return jax.random.uniform(key, dtype=jnp.float64, minval=self.low, maxval=self.high)

    def ppf(self, u):
        return self.low + u * (self.high - self.low)

    @property
    def center(self):
        return 0.5 * (self.low + self.high)


class LogNormal(Distribution):
    """Lognormal: ``median * exp(sigma_log * z)``, z standard normal (always positive)."""

    median: jax.Array = eqx.field(default=1.0, converter=_f64)
    sigma_log: jax.Array = eqx.field(default=0.02, converter=_f64)

    def __check_init__(self):
        if not (np.all(np.asarray(self.median) > 0) and np.all(np.asarray(self.sigma_log) >= 0)):
            raise ValueError("LogNormal: median must be > 0 and sigma_log >= 0.")

    def sample(self, key):
        return self.median * jnp.exp(self.sigma_log * jax.random.normal(key, dtype=jnp.float64))

    def ppf(self, u):
        return self.median * jnp.exp(self.sigma_log * jax.scipy.special.ndtri(u))

    @property
    def center(self):
        return self.median
