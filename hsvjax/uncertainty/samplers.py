"""How a sweep's sample table is drawn: plain Monte Carlo (the default) or quasi-random points.

* :class:`MonteCarlo` — every sample from its own key, ``jax.random.fold_in(key, i)``: sample ``i``
  depends on ``(key, i)`` alone.
* :class:`Sobol` — a scrambled Sobol' sequence (``scipy.stats.qmc.Sobol``), and
  :class:`LatinHypercube` (``scipy.stats.qmc.LatinHypercube``): ``n`` points of the unit cube
  ``[0, 1)^k`` (one axis per input column) that fill it more evenly than independent draws, mapped
  through each input's distribution by its inverse CDF (:meth:`Distribution.ppf`). The set depends
  on ``(key, n)``, so sample ``i`` depends on ``(key, i, n)``: a sweep gets the same rows however it
  is split into chunks or across machines, and a sweep of another ``n`` is another set.

On smooth statistics (a mean final value) quasi-random points reach a given error with fewer runs
than Monte Carlo; Sobol' points keep their balance at powers of two (``n = 2^m``). The samplers draw
on the host (scipy) and are cheap against the simulations.
"""

from __future__ import annotations

import abc
import warnings

import equinox as eqx
import jax
import numpy as np

__all__ = ["AbstractQuasiRandom", "AbstractSampler", "LatinHypercube", "MonteCarlo", "Sobol"]

#: Points are kept this far inside (0, 1), so an inverse CDF never meets 0 or 1.
_EDGE = 1e-12


class AbstractSampler(eqx.Module):
    """A way of drawing the ``n`` rows of a sample table (module docstring)."""

    def describe(self) -> dict:
        """The sampler's name and settings (a sweep's manifest records them)."""
        return {"type": type(self).__name__} | {
            k: getattr(self, k) for k in getattr(self, "__dataclass_fields__", {})
        }


class MonteCarlo(AbstractSampler):
    """Independent draws, each from ``jax.random.fold_in(key, i)`` (the default)."""


class AbstractQuasiRandom(AbstractSampler):
    """A sampler of ``n`` points of the unit cube at once (:meth:`unit_points`)."""

    @abc.abstractmethod
    def _engine(self, d: int, rng):
        """The ``scipy.stats.qmc`` engine of dimension ``d`` seeded by ``rng``."""

    def unit_points(self, key, n: int, d: int) -> np.ndarray:
        """The ``(n, d)`` points in ``(0, 1)`` of the set drawn from ``key`` (a function of
        ``(key, n, d)`` only)."""
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"{type(self).__name__}: n must be an integer >= 1, got {n!r}.")
        seed = np.asarray(jax.random.key_data(jax.random.fold_in(key, 0x5A4D))).ravel()
        rng = np.random.default_rng([int(s) for s in seed])
        with warnings.catch_warnings():
            # Sobol' points lose their balance when n is not a power of two; documented above
            warnings.filterwarnings("ignore", message=".*balance properties of Sobol")
            u = self._engine(d, rng).random(int(n))
        return np.clip(u, _EDGE, 1.0 - _EDGE)


class Sobol(AbstractQuasiRandom):
    """A Sobol' sequence, scrambled (Owen's scrambling with a random shift: ``scramble=True``, the
    default) from the key; ``scramble=False`` gives the plain sequence, whose first point is the
    cube's corner (kept ``1e-12`` inside it). Best at ``n = 2^m``."""

    scramble: bool = eqx.field(static=True, default=True)

    def _engine(self, d, rng):
        from scipy.stats import qmc

        return qmc.Sobol(d, scramble=self.scramble, seed=rng)


class LatinHypercube(AbstractQuasiRandom):
    """A Latin hypercube: each axis cut into ``n`` equal strata with one point in each, the strata
    paired at random from the key."""

    def _engine(self, d, rng):
        from scipy.stats import qmc

        return qmc.LatinHypercube(d, seed=rng)
