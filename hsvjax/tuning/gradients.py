"""Gradient modes of the tuning loop, as objects: :class:`Forward` (forward-mode sensitivities: one
Jacobian-vector product per free parameter, batched, through diffrax's ``ForwardMode``),
:class:`Reverse` (checkpointed reverse mode, for many parameters) and :class:`Auto` (the default:
forward for few free parameters, reverse beyond and for line searches); :func:`value_and_grad` of a
:class:`~hsvjax.tuning.Problem` and :func:`checkpoints_for` (reverse-mode checkpoints sized to the
actual step count)."""

from __future__ import annotations

import abc
import dataclasses
import math
import warnings

import diffrax
import equinox as eqx
import jax
import numpy as np

from .. import _config
from .objectives import SimulationCost
from .problem import Problem

__all__ = [
    "AbstractGradientMode",
    "Forward",
    "Reverse",
    "Auto",
    "RUNTIME_MAX_FORWARD",
    "NATIVE_MAX_FORWARD",
    "value_and_grad",
    "checkpoints_for",
    "gradient_cost_ratio",
]


def _n_params(params) -> int:
    return int(sum(np.size(x) for x in jax.tree_util.tree_leaves(params)))


def _set_adjoint(problem, adjoint):
    """``problem`` with every :class:`SimulationCost` in it differentiated by ``adjoint``."""
    is_cost = lambda x: isinstance(x, SimulationCost)
    return jax.tree_util.tree_map(
        lambda x: dataclasses.replace(x, adjoint=adjoint) if is_cost(x) else x,
        problem,
        is_leaf=is_cost,
    )


class AbstractGradientMode(eqx.Module):
    """How :func:`optimize` differentiates the objective."""

    @abc.abstractmethod
    def resolve(self, n_params: int, line_search: bool = False) -> AbstractGradientMode:
        """The concrete mode for ``n_params`` free parameters."""

    @abc.abstractmethod
    def prepare(self, problem: Problem) -> Problem:
        """``problem`` with its simulations set up for this mode (their diffrax adjoint)."""

    @abc.abstractmethod
    def value_and_grad(self, fn, params):
        """``(fn(params), d fn / d params)``."""


class Forward(AbstractGradientMode):
    """Forward-mode sensitivities: the objective's Jacobian-vector products along every free
    parameter direction, batched (``jax.jacfwd``), through diffrax's ``ForwardMode`` (the solver
    differentiated step by step, "discretise then differentiate", as DiffTune's sensitivity
    propagation). One pass carries the trajectory and its ``p`` tangents together, so the cost is
    about ``1 + p c`` simulations with ``c`` below 1 and no stored trajectory: the mode for a few
    gains. Objectives that simulate outside :class:`SimulationCost` must be forward-differentiable
    themselves (diffrax's default checkpointed adjoint is reverse-only)."""

    def resolve(self, n_params, line_search=False):
        if line_search:
            raise ValueError(
                "a line-search optimiser (e.g. optax.lbfgs) differentiates in reverse mode "
                "inside its line search: use gradient=Reverse() or Auto() with it."
            )
        return self

    def prepare(self, problem):
        return _set_adjoint(problem, diffrax.ForwardMode())

    def value_and_grad(self, fn, params):
        grad, value = jax.jacfwd(lambda p: (lambda v: (v, v))(fn(p)), has_aux=True)(params)
        return value, grad


class Reverse(AbstractGradientMode):
    """Checkpointed reverse mode (``diffrax.RecursiveCheckpointAdjoint``): one backward pass for any
    number of parameters, the mode for many gains. ``checkpoints``: how many solver steps are
    stored; give about the number of steps the run takes (``Simulation.num_steps``, or
    :func:`checkpoints_for`) and nothing is recomputed (memory: one solver state per checkpoint and ensemble member). Default None:
    diffrax's choice, about ``sqrt(2 max_steps)`` checkpoints, which for a run of a few thousand
    steps under a ``max_steps`` of 20,000 recomputes the forward pass several times. With
    ``checkpoints=None`` in a process whose ``XLA_FLAGS`` carry :func:`hsvjax.prefer_native_loops`'s
    flag, :meth:`prepare` warns (the recomputation can then give a wrong gradient); that warning is
    the only place the gradient modes read process state, and it changes no result."""

    checkpoints: int | None = None

    def __check_init__(self):
        if self.checkpoints is not None and self.checkpoints < 1:
            raise ValueError(
                f"Reverse(checkpoints={self.checkpoints}): give a positive number of checkpoints "
                "(about the solver steps of a run) or None."
            )

    def resolve(self, n_params, line_search=False):
        return self

    def prepare(self, problem):
        if self.checkpoints is None and _config.native_loops_active() and _has_simulation(problem):
            warnings.warn(
                "Reverse(checkpoints=None) under hj.prefer_native_loops(): diffrax's default "
                "checkpoints recompute the forward pass, which native loops need not repeat bit "
                "for bit, and the gradient can then be wrong. Give checkpoints of about the "
                "solver steps of a run (tu.checkpoints_for), or use tu.Auto() or tu.Forward().",
                stacklevel=2,
            )
        return _set_adjoint(
            problem, diffrax.RecursiveCheckpointAdjoint(checkpoints=self.checkpoints)
        )

    def value_and_grad(self, fn, params):
        return jax.value_and_grad(fn)(params)


# Auto's forward-mode limits (free parameters): its default, for XLA's runtime, and the one to
# pass under hj.prefer_native_loops() (see Auto).
RUNTIME_MAX_FORWARD = 16
NATIVE_MAX_FORWARD = 4


class Auto(AbstractGradientMode):
    """:class:`Forward` for at most ``max_forward`` free parameters (scalar entries), else
    :class:`Reverse`; always reverse under a line-search optimiser. ``max_forward``: default
    :data:`RUNTIME_MAX_FORWARD` (16), for XLA's ordinary runtime; pass
    :data:`NATIVE_MAX_FORWARD` (4) in a program that calls :func:`hsvjax.prefer_native_loops`, as
    ``tuning/optimize_gains.py`` does. The limit is this argument only: ``Auto`` reads no process
    state.

    Why 16 on XLA's runtime: the runtime's per-kernel dispatch, not the arithmetic, sets the cost
    of a simulation, and the forward-mode tangents ride along almost free, so forward mode is the
    cheaper one (and stores no trajectory) up to about that many parameters on the γ-step and
    climb tuning problems (``benchmarks/gradient_cost.py``; its README gives the costs).

    Why 4 under native loops: there the dispatch is gone and the arithmetic is the cost, so every
    tangent adds most of an evaluation, and reverse mode with sized checkpoints is cheaper beyond
    a few parameters (same benchmark).

    ``checkpoints`` of the reverse mode: ``"auto"`` (default) sizes them to the problem's runs by
    :func:`checkpoints_for` when the gradient is first taken (one extra forward simulation,
    compiled once; much cheaper than diffrax's default, and recomputes nothing, which native
    loops need), an int fixes them, ``None`` leaves diffrax's default."""

    max_forward: int = RUNTIME_MAX_FORWARD
    checkpoints: int | str | None = "auto"

    def __check_init__(self):
        if isinstance(self.checkpoints, str) and self.checkpoints != "auto":
            raise ValueError(
                f"Auto(checkpoints={self.checkpoints!r}): give 'auto', a positive int or None."
            )
        if not isinstance(self.max_forward, int) or self.max_forward < 0:
            raise ValueError(
                f"Auto(max_forward={self.max_forward!r}): give a number of free parameters >= 0 "
                "(tu.RUNTIME_MAX_FORWARD by default, tu.NATIVE_MAX_FORWARD under "
                "hj.prefer_native_loops())."
            )

    def forward_limit(self) -> int:
        """The most free parameters differentiated in forward mode (``max_forward``)."""
        return self.max_forward

    def resolve(self, n_params, line_search=False):
        if line_search or n_params > self.forward_limit():
            return Reverse(None if self.checkpoints == "auto" else self.checkpoints)
        return Forward()

    def prepare(self, problem):
        raise TypeError("Auto() picks a mode first: call .resolve(n_params).")

    def value_and_grad(self, fn, params):
        return self.resolve(_n_params(params)).value_and_grad(fn, params)


def value_and_grad(
    problem: Problem, params=None, key=None, gradient: AbstractGradientMode | None = None
):
    """The loss and its gradient at unconstrained ``params`` (default the space's initial ones), jitted,
    differentiated by ``gradient`` (default :class:`Auto`). Returns ``(value, grad)`` with ``grad``
    shaped like ``params``. (:class:`Auto` sizes reverse-mode checkpoints with one forward run per
    call; in a loop, pass the resolved mode, e.g. ``Reverse(checkpoints_for(problem))``.)"""
    params = problem.space.params() if params is None else params
    return _with_fallback(
        problem,
        gradient,
        params,
        False,
        lambda arrays, static, mode: _value_and_grad(params, key, arrays, static, mode),
        key,
    )[0]


class _StepCount(eqx.Module):
    """A :class:`SimulationCost` that returns the solver steps of its run instead of the cost."""

    cost: SimulationCost

    def __call__(self, ctrl, veh):
        return self.cost.simulate(ctrl, veh).num_steps.astype(float)


def checkpoints_for(problem: Problem, params=None, key=None, *, margin: float = 1.25) -> int:
    """A checkpoint count for :class:`Reverse` sized to the problem's runs: the most solver steps
    any of its simulations takes at ``params`` (one forward pass, compiled once), times ``margin``,
    plus 16. Use it as ``Reverse(checkpoints=checkpoints_for(problem))`` so that reverse mode
    stores every step instead of recomputing them from diffrax's default ``sqrt(2 max_steps)``
    checkpoints (memory: one solver state per checkpoint and member)."""
    from .risk import AbstractRisk, WorstCase

    params = problem.space.params() if params is None else params
    is_node = lambda x: isinstance(x, (SimulationCost, AbstractRisk))
    swap = lambda x: (
        _StepCount(x)
        if isinstance(x, SimulationCost)
        else WorstCase()
        if isinstance(x, AbstractRisk)
        else x
    )
    counting = jax.tree_util.tree_map(swap, problem, is_leaf=is_node)
    if not any(
        isinstance(x, _StepCount)
        for x in jax.tree_util.tree_leaves(counting, is_leaf=lambda x: isinstance(x, _StepCount))
    ):
        raise ValueError("checkpoints_for: this problem has no SimulationCost to count steps of.")
    arrays, static = eqx.partition(counting, eqx.is_array)
    steps = float(_loss(params, key, arrays, static))
    return int(math.ceil(margin * steps)) + 16


@eqx.filter_jit
def _loss(params, k, arrays, static):
    return eqx.combine(arrays, static).loss(params, k)


def _forward_unsupported(err: Exception) -> bool:
    """Whether ``err`` is JAX refusing forward mode through a reverse-only (custom_vjp) piece, such
    as a simulation left on diffrax's checkpointed adjoint outside :class:`SimulationCost`."""
    return isinstance(err, TypeError) and "custom_vjp" in str(err)


def _has_simulation(problem) -> bool:
    is_cost = lambda x: isinstance(x, SimulationCost)
    return any(is_cost(x) for x in jax.tree_util.tree_leaves(problem, is_leaf=is_cost))


def _sized(chooser, mode, problem, params, key):
    """``mode`` with its checkpoints sized by :func:`checkpoints_for` where ``chooser`` is an
    :class:`Auto` asking for that and the problem simulates."""
    if (
        isinstance(chooser, Auto)
        and chooser.checkpoints == "auto"
        and isinstance(mode, Reverse)
        and _has_simulation(problem)
    ):
        return Reverse(checkpoints_for(problem, params, key))
    return mode


def _with_fallback(problem, gradient, params, line_search, call, key=None):
    """``call(arrays, static, mode)`` in the resolved mode; under :class:`Auto`, a forward mode that
    the objective cannot take falls back to reverse, and reverse mode gets checkpoints sized to the
    runs. Returns ``(output, mode, arrays, static)``."""
    if gradient is not None and not isinstance(gradient, AbstractGradientMode):
        raise TypeError(
            f"gradient must be hj.tuning.Forward(), Reverse() or Auto(), got {gradient!r}."
        )
    chooser = Auto() if gradient is None else gradient
    mode = _sized(chooser, chooser.resolve(_n_params(params), line_search), problem, params, key)
    arrays, static = eqx.partition(mode.prepare(problem), eqx.is_array)
    try:
        return call(arrays, static, mode), mode, arrays, static
    except TypeError as err:
        if not (
            isinstance(chooser, Auto) and isinstance(mode, Forward) and _forward_unsupported(err)
        ):
            raise
    # Auto resolves to reverse mode under a line search: the fallback
    mode = _sized(chooser, chooser.resolve(_n_params(params), True), problem, params, key)
    arrays, static = eqx.partition(mode.prepare(problem), eqx.is_array)
    return call(arrays, static, mode), mode, arrays, static


@eqx.filter_jit
def _value_and_grad(params, k, arrays, static, mode):
    prob = eqx.combine(arrays, static)
    return mode.value_and_grad(lambda p: prob.loss(p, k), params)


def gradient_cost_ratio(
    problem: Problem,
    params=None,
    key=None,
    gradient: AbstractGradientMode | None = None,
    *,
    pairs: int = 15,
):
    """``(seconds per evaluation, gradient cost in evaluations)`` of ``problem`` at ``params``: the
    jitted ``value_and_grad`` (in the mode ``gradient`` resolves to, default :class:`Auto`) and the
    jitted loss, timed in alternation ``pairs`` times after compilation; the ratio is the median of
    the per-pair ratios. Load from other jobs slows both members of a pair alike, so the ratio stays
    steady on a shared machine where single wall times do not: the budget of a comparison between
    gradient and black-box optimisers charges a gradient evaluation this many evaluations."""
    import statistics
    import time

    if pairs < 1:
        raise ValueError(f"gradient_cost_ratio: pairs must be >= 1, got {pairs}.")
    params = problem.space.params() if params is None else params
    run = lambda a, s, m: jax.block_until_ready(_value_and_grad(params, key, a, s, m))
    _, mode, arrays, static = _with_fallback(problem, gradient, params, False, run, key)
    loss = lambda: _loss(params, key, arrays, static)
    vg = lambda: _value_and_grad(params, key, arrays, static, mode)
    jax.block_until_ready(loss())
    t_e, ratios = [], []
    for _ in range(pairs):
        t = time.perf_counter()
        jax.block_until_ready(loss())
        te = time.perf_counter() - t
        t = time.perf_counter()
        jax.block_until_ready(vg())
        ratios.append((time.perf_counter() - t) / te)
        t_e.append(te)
    return statistics.median(t_e), statistics.median(ratios)
