"""The tuning loop: a :class:`Problem` (gain space + controller + objective), gradient-based
minimisation with any optax optimiser (:func:`optimize`), the random-search baseline in the same
framework (:func:`random_search`) and evaluation at explicit gains (:func:`evaluate`).

The optimiser is an object, as in optax: any ``optax.GradientTransformation`` (default
``optax.chain(optax.clip_by_global_norm(1.0), optax.adam(0.1))``). Optimisers that need the
objective itself, such as ``optax.lbfgs()`` with its line search, are recognised by their state and
given ``value``, ``grad`` and ``value_fn``.

The gradient mode is an object too: :class:`Forward` (forward-mode sensitivities: one Jacobian-
vector product per free parameter, batched, through diffrax's ``ForwardMode``, so a gradient costs
about ``1 + p c`` simulations with ``c < 1``), :class:`Reverse` (checkpointed reverse mode, for many
parameters) or :class:`Auto` (the default: forward for at most ``max_forward`` free parameters,
reverse beyond, and reverse for line-search optimisers, which differentiate in reverse mode inside).
"""

from __future__ import annotations

import csv
import functools
import json
import math
import os
import time
from dataclasses import dataclass, field

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .gradients import AbstractGradientMode, _with_fallback
from .problem import Problem
from .spaces import GainSpace

__all__ = ["History", "TuningResult", "optimize", "random_search", "evaluate", "default_optimizer"]


@dataclass
class History:
    """Per-iteration record of a tuning run."""

    cost: list = field(default_factory=list)
    grad_norm: list = field(default_factory=list)
    gains: list = field(default_factory=list)
    wall: list = field(default_factory=list)
    best_cost: list = field(default_factory=list)
    #: value-and-gradient evaluations each step made: 1 for a first-order optimiser; the line
    #: search's trials for ``optax.lbfgs`` (plus the starting point's on the first step)
    evals: list = field(default_factory=list)

    def save_csv(self, path):
        names = sorted(self.gains[0]) if self.gains else []
        with open(path, "w", newline="") as f:
            w = csv.writer(f)
            flat = lambda g: [x for k in names for x in np.ravel(g[k]).tolist()]
            heads = [
                f"{k}[{i}]" if np.size(self.gains[0][k]) > 1 else k
                for k in names
                for i in range(np.size(self.gains[0][k]))
            ]
            w.writerow(["iteration", "cost", "best_cost", "grad_norm", "wall_s"] + heads)
            for i in range(len(self.cost)):
                w.writerow(
                    [i, self.cost[i], self.best_cost[i], self.grad_norm[i], self.wall[i]]
                    + flat(self.gains[i])
                )


@dataclass
class TuningResult:
    """Outcome of :func:`optimize` or :func:`random_search`: the best gains found (all gains, numpy),
    their cost, the starting cost, the history, the best controller, and how many objective
    evaluations were spent (``n_evals``; gradient evaluations count once each) and the wall time;
    ``gradient`` the gradient mode used (:class:`Forward` or :class:`Reverse`)."""

    gains: dict
    cost: float
    initial_cost: float
    history: History
    ctrl: object
    n_evals: int
    wall: float
    method: str
    stopped: str = ""
    n_bad_gradients: int = 0
    gradient: object = None

    def save(self, folder, space: GainSpace | None = None):
        os.makedirs(folder, exist_ok=True)
        with open(os.path.join(folder, "gains.json"), "w") as f:
            json.dump(
                dict(
                    method=self.method,
                    cost=self.cost,
                    initial_cost=self.initial_cost,
                    gains={k: np.asarray(v).tolist() for k, v in self.gains.items()},
                    n_evals=self.n_evals,
                    wall_s=self.wall,
                    stopped=self.stopped,
                ),
                f,
                indent=2,
            )
        self.history.save_csv(os.path.join(folder, "history.csv"))


def _progress(total, desc, enabled):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, leave=False, dynamic_ncols=True)


def _numpy_gains(g):
    return {k: np.asarray(v) for k, v in g.items()}


@functools.cache
def default_optimizer(
    learning_rate: float = 0.1, clip: float = 1.0
) -> optax.GradientTransformation:
    """Adam on the unconstrained parameters, gradient clipped to global norm ``clip``. The same
    settings return the same object, so repeated runs reuse the compiled step (the step is
    compiled per optimiser object: reuse yours across calls for the same effect)."""
    return optax.chain(optax.clip_by_global_norm(clip), optax.adam(learning_rate))


def _uses_value_fn(opt, params) -> bool:
    """Whether the optimiser keeps the objective's value in its state (a line search, e.g.
    ``optax.lbfgs()``): those get ``value``, ``grad`` and ``value_fn`` in ``update``."""
    state = jax.eval_shape(opt.init, params)
    return bool(optax.tree_utils.tree_get_all_with_path(state, "value"))


def optimize(
    problem: Problem,
    optimizer: optax.GradientTransformation | None = None,
    *,
    steps: int = 50,
    patience: int = 15,
    rel_tol: float = 1e-4,
    key=None,
    resample: bool = False,
    progress: bool = True,
    params=None,
    max_wall: float | None = None,
    starts: int = 0,
    start_ranges: dict | None = None,
    gradient: AbstractGradientMode | None = None,
) -> TuningResult:
    """Minimise ``problem`` over its free gains.

    Arguments:
        problem: a :class:`Problem`.
        optimizer: an ``optax.GradientTransformation`` on the unconstrained parameters (O(1):
            logits or logs of the gains); default :func:`default_optimizer` (Adam, 0.1, clipped).
            ``optax.lbfgs()`` (a line search) needs a fixed objective, so ``resample`` must be False.
        steps: maximum number of iterations (one gradient evaluation each; a line search adds its
            own evaluations).
        patience, rel_tol: stop when the best cost has not improved by ``rel_tol`` (relative) for
            ``patience`` iterations.
        key: ``jax.random`` key; iteration ``i`` sees ``fold_in(key, i)`` when ``resample`` (a fresh
            ensemble per iteration), else ``key`` itself. Same key, same run.
        params: starting unconstrained parameters (default the space's initial gains).
        max_wall: stop after this many seconds.
        starts: if > 0, first evaluate ``starts`` random gain sets (uniform in ``start_ranges``,
            default the bounds) together with the initial gains and start from the best of them.
            They count in ``n_evals`` and in the history.
        gradient: how the objective is differentiated (:class:`Forward`, :class:`Reverse`); default
            :class:`Auto` (forward for at most 16 free parameters, reverse beyond and under a line
            search).

    Non-finite gradient entries are set to zero (so one bad ensemble member cannot poison an
    update) and counted in ``TuningResult.n_bad_gradients``. Raises ``FloatingPointError`` when the
    objective is not finite at the starting gains.

    Returns a :class:`TuningResult` with the best gains seen (not the last).
    """
    opt = default_optimizer() if optimizer is None else optimizer
    if not isinstance(opt, optax.GradientTransformation):
        raise TypeError(
            f"optimizer must be an optax.GradientTransformation (e.g. optax.adam(0.1)), got {opt!r}."
        )
    key = jax.random.key(0) if key is None else key
    params = problem.space.params() if params is None else params
    line_search = _uses_value_fn(opt, params)
    if line_search and resample:
        raise ValueError(
            "A line-search optimiser (e.g. optax.lbfgs) needs a fixed objective: use "
            "resample=False, or a first-order optimiser such as optax.adam."
        )
    pre = None
    if starts > 0:
        pre = random_search(
            problem,
            starts,
            jax.random.fold_in(key, 2**31 - 1),
            ranges=start_ranges,
            progress=False,
            eval_key=key,
        )
        c0 = evaluate(problem, problem.space.gains(params), key)
        if pre.cost < c0:
            params = problem.space.params({k: jnp.asarray(v) for k, v in pre.gains.items()})

    mode = arrays = static = None
    _step = _step_line_search if line_search else _step_first_order
    state = opt.init(params)
    hist = History() if pre is None else pre.history
    best = (math.inf, params)
    since_best = 0
    n_bad = 0
    stopped = "steps"
    bar = _progress(steps, "tuning", progress)
    t_start = time.perf_counter()
    initial_cost = None
    for i in range(steps):
        k = jax.random.fold_in(key, i) if resample else key
        t0 = time.perf_counter()
        if (
            mode is None
        ):  # first step: resolve the gradient mode (and fall back if forward cannot run)
            out, mode, arrays, static = _with_fallback(
                problem,
                gradient,
                params,
                line_search,
                lambda a, s_, m: _step(params, state, k, a, s_, opt, m),
                k,
            )
        else:
            out = _step(params, state, k, arrays, static, opt, mode)
        new_params, state, value, gnorm, bad, evals = out
        value = float(value)
        n_bad += int(bad)
        dt = time.perf_counter() - t0
        if initial_cost is None:
            initial_cost = value
            if not math.isfinite(value):
                raise FloatingPointError(
                    "the objective is not finite at the starting gains; check the "
                    "initial gains and the scenario (a departure should give a "
                    "finite penalty)."
                )
        hist.cost.append(value)
        hist.grad_norm.append(float(gnorm))
        hist.gains.append(_numpy_gains(problem.space.gains(params)))
        hist.wall.append(dt)
        hist.evals.append(int(evals) + int(line_search and i == 0))
        finite = math.isfinite(value)
        significant = finite and (
            not math.isfinite(best[0]) or value < best[0] - rel_tol * abs(best[0])
        )
        if finite and value < best[0]:
            best = (value, params)
        since_best = 0 if significant else since_best + 1
        hist.best_cost.append(best[0] if pre is None else min(best[0], pre.cost))
        params = new_params
        if bar is not None:
            bar.update(1)
            bar.set_postfix(cost=f"{value:.4g}", best=f"{best[0]:.4g}", gnorm=f"{float(gnorm):.2g}")
        if since_best >= patience:
            stopped = f"no improvement for {patience} iterations"
            break
        if max_wall is not None and time.perf_counter() - t_start > max_wall:
            stopped = "wall-time limit"
            break
    if bar is not None:
        bar.close()
    best_gains = problem.space.gains(best[1])
    return TuningResult(
        gains=_numpy_gains(best_gains),
        cost=best[0],
        initial_cost=initial_cost,
        history=hist,
        ctrl=problem.space.apply_fn(problem.ctrl, best_gains),
        n_evals=len(hist.cost),
        wall=time.perf_counter() - t_start,
        method="gradient",
        stopped=stopped,
        n_bad_gradients=n_bad,
        gradient=mode,
    )


@eqx.filter_jit
def _step_first_order(params, state, k, arrays, static, opt, mode):
    prob = eqx.combine(arrays, static)
    value, grad = mode.value_and_grad(lambda p: prob.loss(p, k), params)
    grad, bad = _sanitize(grad)
    updates, state = opt.update(grad, state, params)
    return optax.apply_updates(params, updates), state, value, optax.tree.norm(grad), bad, 1


@eqx.filter_jit
def _step_line_search(params, state, k, arrays, static, opt, mode):
    prob = eqx.combine(arrays, static)
    fn = lambda p: prob.loss(p, k)
    value, grad = optax.value_and_grad_from_state(fn)(params, state=state)
    grad, bad = _sanitize(grad)
    updates, state = opt.update(grad, state, params, value=value, grad=grad, value_fn=fn)
    trials = optax.tree_utils.tree_get(state, "num_linesearch_steps", 1)
    return optax.apply_updates(params, updates), state, value, optax.tree.norm(grad), bad, trials


@eqx.filter_jit
def _evaluate_batch(gs, arrays, static, k):
    prob = eqx.combine(arrays, static)
    return jax.vmap(lambda g: prob.cost_of_gains(g, k))(gs)


@eqx.filter_jit
def _evaluate_one(g, arrays, static, k):
    return eqx.combine(arrays, static).cost_of_gains(g, k)


def _sanitize(grad):
    """Non-finite gradient entries -> 0 (counted), so one bad member cannot poison an update."""
    leaves = jax.tree_util.tree_leaves(grad)
    bad = sum(jnp.sum(~jnp.isfinite(g)) for g in leaves)
    return jax.tree_util.tree_map(lambda g: jnp.where(jnp.isfinite(g), g, 0.0), grad), bad


def random_search(
    problem: Problem,
    n_samples: int,
    key,
    *,
    ranges: dict | None = None,
    batch: int = 16,
    progress: bool = True,
    eval_key=None,
) -> TuningResult:
    """Random search (the thesis' §4.3 search, generalised to any objective): ``n_samples`` gain sets uniform in ``ranges`` (default the free gains'
    bounds), evaluated ``batch`` at a time (vmapped), keeping the lowest cost. Deterministic for a
    fixed ``key``. ``eval_key`` is passed to the objective (for a resampling ensemble). The history
    holds every sample in order (``best_cost`` is the running best)."""
    samples = problem.space.sample(key, n_samples, ranges)
    arrays, static = eqx.partition(problem, eqx.is_array)
    hist = History()
    best = (math.inf, None)
    bar = _progress(n_samples, "random search", progress)
    t_start = time.perf_counter()
    for i in range(0, n_samples, batch):
        gs = {k: v[i : i + batch] for k, v in samples.items()}
        t0 = time.perf_counter()
        c = np.asarray(_evaluate_batch(gs, arrays, static, eval_key))
        dt = (time.perf_counter() - t0) / len(c)
        for j, cj in enumerate(c):
            g = {k: np.asarray(v[j]) for k, v in gs.items()}
            if math.isfinite(cj) and cj < best[0]:
                best = (float(cj), g)
            hist.cost.append(float(cj))
            hist.grad_norm.append(float("nan"))
            hist.gains.append({**_numpy_gains(problem.space.initial), **g})
            hist.wall.append(dt)
            hist.best_cost.append(best[0])
        if bar is not None:
            bar.update(len(c))
            bar.set_postfix(best=f"{best[0]:.4g}")
    if bar is not None:
        bar.close()
    if best[1] is None:
        raise FloatingPointError("random_search: no sample gave a finite cost; check the ranges.")
    gains = {**_numpy_gains(problem.space.initial), **best[1]}
    return TuningResult(
        gains=gains,
        cost=best[0],
        initial_cost=float("nan"),
        history=hist,
        ctrl=problem.space.with_gains(problem.ctrl, gains),
        n_evals=n_samples,
        wall=time.perf_counter() - t_start,
        method="random",
    )


def evaluate(problem: Problem, gains: dict, key=None):
    """The objective at explicit gains (jitted; e.g. to validate tuned gains on a held-out ensemble)."""
    arrays, static = eqx.partition(problem, eqx.is_array)
    return float(
        _evaluate_one(
            {k: jnp.asarray(v, dtype=float) for k, v in gains.items()}, arrays, static, key
        )
    )
