"""Gain spaces: named gains with bounds, the unconstrained parametrisation the optimisers move, and
the map that puts gains into a controller.

A gain space maps unconstrained parameters to gains inside their bounds: ``lo + (hi - lo) *
sigmoid(z)`` for two finite bounds, ``lo + exp(z)`` for a lower bound only, ``hi - exp(z)`` for an
upper bound only, the identity for none. Gains may be scalars or arrays (e.g. LQR weight vectors);
gains that are not free stay at their initial values.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._vehicle import Vehicle
from ..controllers.feedback_linearization import FeedbackLinearization
from ..controllers.hierarchical import HierarchicalGains
from ..controllers.rise import RISEGains

__all__ = [
    "GainSpace",
    "HIERARCHICAL_RANGES",
    "HIERARCHICAL_WIDE",
    "hierarchical_space",
    "feedback_linearization_space",
    "RISE_BOUNDS",
    "rise_space",
]


def _forward(z, lo, hi):
    """Unconstrained z -> bounded gain."""
    if math.isfinite(lo) and math.isfinite(hi):
        return lo + (hi - lo) * jax.nn.sigmoid(z)
    if math.isfinite(lo):
        return lo + jnp.exp(z)
    if math.isfinite(hi):
        return hi - jnp.exp(z)
    return z


def _check_names(given, valid, what: str, where: str) -> None:
    """ValueError for names in ``given`` that are not in ``valid`` (a misspelled gain or bound
    name would otherwise be ignored: that gain left unbounded, or at its old value)."""
    unknown = [k for k in given if k not in valid]
    if unknown:
        raise ValueError(
            f"{where}: unknown {what} name(s) {unknown}; the gains of this space are {list(valid)}."
        )


def _inverse(g, lo, hi):
    """Bounded gain -> unconstrained z (gains on a bound are moved 1e-9 of the range inside)."""
    g = jnp.asarray(g, dtype=float)
    if math.isfinite(lo) and math.isfinite(hi):
        eps = 1e-9 * (hi - lo)
        u = (jnp.clip(g, lo + eps, hi - eps) - lo) / (hi - lo)
        return jnp.log(u) - jnp.log1p(-u)
    if math.isfinite(lo):
        return jnp.log(jnp.maximum(g - lo, 1e-300))
    if math.isfinite(hi):
        return jnp.log(jnp.maximum(hi - g, 1e-300))
    return g


class GainSpace(eqx.Module):
    """Named gains with bounds and an ``apply(ctrl, gains) -> ctrl`` that puts them into a
    controller (an equinox Module: its initial gains are arrays, the rest is structure).

    Arguments:
        initial: ``{name: value}`` starting gains (scalars or arrays).
        bounds: ``{name: (lo, hi)}``; ``math.inf``/``-math.inf`` for an open side; missing names are
            unbounded; a name that is not a gain of ``initial`` is refused.
        apply: ``apply(ctrl, gains_dict) -> ctrl`` (pure; traced under jit/vmap/grad).
        free: names the optimiser may move (default all); the others stay at ``initial``.

    Raises ``ValueError`` for free or bound names not in the space, bounds out of order or not two
    numbers, or initial gains outside their bounds. Methods that take gains by name
    (:meth:`with_gains`, :meth:`with_initial`, :meth:`params`, :meth:`sample`'s ``ranges``) refuse
    names that are not gains of the space.
    """

    initial: dict
    names: tuple = eqx.field(static=True)
    bound_pairs: tuple = eqx.field(static=True)
    apply_fn: Callable = eqx.field(static=True)
    free: tuple = eqx.field(static=True)

    def __init__(self, initial: dict, bounds: dict, apply: Callable, free=None):
        if not isinstance(initial, dict) or not isinstance(bounds, dict):
            raise TypeError(
                "GainSpace(initial, bounds, apply): initial and bounds must be dicts keyed by gain "
                f"name, got {type(initial).__name__} and {type(bounds).__name__}."
            )
        self.names = tuple(initial)
        _check_names(bounds, self.names, "bound", "GainSpace")
        self.initial = {k: jnp.asarray(v, dtype=float) for k, v in initial.items()}
        self.bound_pairs = tuple((k, _bound_pair(k, bounds.get(k))) for k in self.names)
        self.apply_fn = apply
        if isinstance(free, str):
            free = (free,)
        self.free = self.names if free is None else tuple(free)
        unknown = [k for k in self.free if k not in self.names]
        if unknown:
            raise ValueError(
                f"free gains {unknown} are not in this space; its gains are {self.names}."
            )
        for k in self.names:
            lo, hi = self.bounds[k]
            if not lo < hi:
                raise ValueError(f"gain {k!r}: lower bound {lo} must be below upper bound {hi}.")
            v = np.asarray(self.initial[k])
            if not np.all(np.isfinite(v)):
                raise ValueError(f"gain {k!r}: initial value {v} is not finite; give finite gains.")
            if np.any(v < lo) or np.any(v > hi):
                raise ValueError(
                    f"gain {k!r}: initial value {v} is outside its bounds ({lo}, {hi}); "
                    "change the initial gains or widen the bounds."
                )

    def _check(self, gains, what="gain", where="GainSpace"):
        _check_names(gains, self.names, what, where)

    @property
    def bounds(self) -> dict:
        """``{name: (lo, hi)}``."""
        return dict(self.bound_pairs)

    def with_free(self, free) -> GainSpace:
        """The same space with other free gains."""
        return GainSpace(self.initial, self.bounds, self.apply_fn, free)

    def with_initial(self, gains: dict) -> GainSpace:
        """The same space starting from other gains (a subset may be given)."""
        self._check(gains, where="GainSpace.with_initial")
        init = dict(self.initial)
        init.update({k: jnp.asarray(v, dtype=float) for k, v in gains.items()})
        return GainSpace(init, self.bounds, self.apply_fn, self.free)

    def params(self, gains: dict | None = None) -> dict:
        """Unconstrained parameters of the free gains (of ``gains``, default the initial ones)."""
        if gains is not None:
            self._check(gains, where="GainSpace.params")
        g = self.initial if gains is None else {**self.initial, **gains}
        return {k: _inverse(g[k], *self.bounds[k]) for k in self.free}

    def gains(self, params: dict) -> dict:
        """All gains (free from ``params``, the rest initial)."""
        out = dict(self.initial)
        out.update({k: _forward(params[k], *self.bounds[k]) for k in self.free})
        return out

    def controller(self, ctrl, params: dict):
        """``ctrl`` with the gains of the unconstrained ``params``."""
        return self.apply_fn(ctrl, self.gains(params))

    def with_gains(self, ctrl, gains: dict):
        """``ctrl`` with explicit gains (all of them, or just some; the rest initial)."""
        self._check(gains, where="GainSpace.with_gains")
        return self.apply_fn(
            ctrl, {**self.initial, **{k: jnp.asarray(v, dtype=float) for k, v in gains.items()}}
        )

    def sample(self, key, n: int, ranges: dict | None = None) -> dict:
        """``n`` gain sets, each free gain uniform in ``ranges[name]`` (default its bounds, which must
        then be finite); returns ``{name: array (n, *shape)}`` of the free gains."""
        ranges = {} if ranges is None else ranges
        self._check(ranges, "range", "GainSpace.sample")
        out = {}
        for i, k in enumerate(self.free):
            lo, hi = ranges.get(k, self.bounds[k])
            if not (math.isfinite(lo) and math.isfinite(hi)):
                raise ValueError(
                    f"random sampling of {k!r} needs a finite range; pass ranges={{'{k}': (lo, hi)}}."
                )
            shape = (n,) + jnp.shape(self.initial[k])
            out[k] = jax.random.uniform(jax.random.fold_in(key, i), shape, minval=lo, maxval=hi)
        return out

    def to_json(self, gains: dict) -> dict:
        """Gains as JSON-ready lists."""
        return {k: np.asarray(v).tolist() for k, v in gains.items()}


def _bound_pair(name, pair) -> tuple[float, float]:
    """``(lo, hi)`` as floats (default unbounded); a ValueError for anything but two numbers."""
    if pair is None:
        return (-math.inf, math.inf)
    if isinstance(pair, (str, bytes)) or not hasattr(pair, "__len__") or len(pair) != 2:
        raise ValueError(f"gain {name!r}: bounds must be a pair (lo, hi), got {pair!r}.")
    if any(isinstance(b, (bool, str, bytes)) for b in pair):
        raise ValueError(f"gain {name!r}: bounds must be numbers (lo, hi), got {pair!r}.")
    lo, hi = float(pair[0]), float(pair[1])
    if math.isnan(lo) or math.isnan(hi):
        raise ValueError(
            f"gain {name!r}: a bound is NaN ({pair!r}); use ±math.inf for an open side."
        )
    return lo, hi


HIERARCHICAL_RANGES = dict(K1=(0.0, 0.05), K2=(0.0, 0.5), K3=(0.0, 4.0), K4=(0.0, 10.0))
"""The thesis' Table 4.2 search ranges of the hierarchical gains (docs/references.md)."""

HIERARCHICAL_WIDE = dict(K1=(0.0, 0.5), K2=(0.0, 5.0), K3=(0.0, 10.0), K4=(0.0, 20.0))
"""Wider ranges for simulation-cost tuning on this vehicle; Table 4.2 holds the thesis'."""


def hierarchical_space(ctrl, *, bounds: dict | None = None, free=None) -> GainSpace:
    """K1..K4 of a :class:`hsvjax.controllers.Hierarchical` controller, bounded (default
    :data:`HIERARCHICAL_RANGES`; gains missing from ``bounds`` keep those). A name other than
    K1..K4 in ``bounds`` raises ``ValueError``."""
    bounds = HIERARCHICAL_RANGES if bounds is None else bounds
    _check_names(bounds, ("K1", "K2", "K3", "K4"), "bound", "hierarchical_space")
    bounds = {**HIERARCHICAL_RANGES, **bounds}
    g = ctrl.gains
    initial = dict(K1=g.K1, K2=g.K2, K3=g.K3, K4=g.K4)
    initial = {k: jnp.clip(v, bounds[k][0], bounds[k][1]) for k, v in initial.items()}
    return GainSpace(initial, bounds, _apply_hierarchical, free)


def _apply_hierarchical(c, gains):
    """K1..K4 into a hierarchical controller (one module-level function: a space built again is
    equal to the first, so the tuning step compiled for it is reused instead of retraced)."""
    return eqx.tree_at(lambda c: c.gains, c, HierarchicalGains(**gains))


def feedback_linearization_space(
    veh: Vehicle,
    *,
    integral: bool = True,
    omega_ref: float = 1.0,
    weight_bounds=(1e-3, 1e3),
    free=None,
    initial: dict | None = None,
) -> GainSpace:
    """The feedback-linearizing controller of Parker et al. 2007 tuned through its LQR weights (positive, in ``weight_bounds``, log-scaled):
    ``Q_V`` (4), ``R_V``, ``Q_gamma`` (4), ``R_gamma``; the gains come out of the differentiable
    Riccati solver, so every point of the space is a stabilising outer loop. ``veh`` is the
    nominal design vehicle. Default start: the paper's weights."""
    init = dict(
        Q_V=jnp.array([10.0, 1.0, 1.0, 1.0]),
        R_V=jnp.asarray(1.0),
        Q_gamma=jnp.ones(4),
        R_gamma=jnp.asarray(0.1),
    )
    init.update(initial or {})
    lo, hi = weight_bounds

    # log-scaled bounded weights: the space holds log10 of the weights
    log_init = {k: jnp.log10(jnp.asarray(v, dtype=float)) for k, v in init.items()}
    log_bounds = {k: (math.log10(lo), math.log10(hi)) for k in init}

    def apply(c, logw):
        w = {k: 10.0**v for k, v in logw.items()}
        return FeedbackLinearization.from_weights(
            veh,
            w["Q_V"],
            w["R_V"],
            w["Q_gamma"],
            w["R_gamma"],
            integral=integral,
            omega_ref=omega_ref,
        )

    return GainSpace(log_init, log_bounds, apply, free)


#: Default bounds of each gain (plant units), searched on a log10 scale.
RISE_BOUNDS = dict(
    alpha=(0.1, 100.0), k_s=(1e-2, 1e3), k_u=(1e-6, 1.0), k_beta=(1e-6, 10.0), k_gamma=(0.05, 5.0)
)


def rise_space(ctrl, *, bounds: dict | None = None, free=None) -> GainSpace:
    """The gains ``alpha``, ``k_s``, ``k_u``, ``k_beta``, ``k_gamma`` of a RISE controller as a
    :class:`hsvjax.tuning.GainSpace`, held as log10 of the gains within ``bounds`` (default
    :data:`RISE_BOUNDS`). Use it with :class:`hsvjax.controllers.RISE` with ``switching=Tanh(eps)`` (``rise.smooth(eps)``): the
    default ``Sign()`` has no useful derivative. The design (reference model, B0) is
    kept; only the gains move."""
    if bounds is not None:
        _check_names(bounds, tuple(RISE_BOUNDS), "bound", "rise_space")
    bounds = RISE_BOUNDS if bounds is None else {**RISE_BOUNDS, **bounds}
    g = ctrl.gains
    init = dict(alpha=g.alpha, k_s=g.k_s, k_u=g.k_u, k_beta=g.k_beta, k_gamma=g.k_gamma)
    log_init, log_bounds = {}, {}
    for k, v in init.items():
        lo, hi = bounds[k]
        log_init[k] = jnp.log10(jnp.clip(jnp.asarray(v, dtype=float), lo, hi))
        log_bounds[k] = (math.log10(lo), math.log10(hi))

    def apply(c, logg):
        return eqx.tree_at(lambda c: c.gains, c, RISEGains(**{k: 10.0**v for k, v in logg.items()}))

    return GainSpace(log_init, log_bounds, apply, free)
