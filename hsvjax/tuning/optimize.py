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

import contextlib
import csv
import functools
import json
import math
import os
import signal
import tempfile
import threading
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
        """Write the history as CSV (to a temporary file renamed over ``path``)."""
        names = sorted(self.gains[0]) if self.gains else []
        with _atomic(path, "w", newline="") as f:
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


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def _atomic(path, mode="w", **kw):
    """Open a temporary file beside ``path``; on success it is renamed over ``path`` (a reader sees
    the old file or the new one, never half of one); on an error it is removed."""
    path = os.fspath(path)
    fd, tmp = tempfile.mkstemp(
        prefix=f".{os.path.basename(path)}.", suffix=".tmp", dir=os.path.dirname(path) or "."
    )
    try:
        os.fchmod(fd, 0o666 & ~_umask())  # as open() would make it, not mkstemp's 0o600
        with os.fdopen(fd, mode, **kw) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


@dataclass
class TuningResult:
    """Outcome of :func:`optimize` or :func:`random_search`: the best gains found (all gains, numpy),
    their cost, the starting cost, the history, the best controller, and how many objective
    evaluations were spent (``n_evals``; gradient evaluations count once each) and the wall time;
    ``gradient`` the gradient mode used (:class:`Forward` or :class:`Reverse`).

    ``initial_cost`` is the cost where the gradient steps started (with ``starts``, the best random
    start); ``initial_gains_cost`` the cost at the starting gains themselves (``params``, default
    the space's initial gains), the number to set beside them. ``stopped`` says why the run ended
    (``"interrupted"`` after a ``KeyboardInterrupt`` with ``interruptible=True``)."""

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
    initial_gains_cost: float = float("nan")

    def __repr__(self):
        """A short summary: method, costs, budget, why it stopped and the gains (the history and
        the controller are fields)."""
        gains = ", ".join(
            f"{k}={np.array2string(np.asarray(v), precision=4, separator=', ')}"
            for k, v in self.gains.items()
        )
        return (
            f"TuningResult({self.method}: cost {self.initial_cost:.6g} -> {self.cost:.6g} in "
            f"{self.n_evals} evaluations, {self.wall:.1f} s"
            + (f", stopped: {self.stopped}" if self.stopped else "")
            + (f", {self.n_bad_gradients} bad gradients" if self.n_bad_gradients else "")
            + f"; {gains})"
        )

    __str__ = __repr__

    def save(
        self,
        folder,
        space: GainSpace | None = None,
        *,
        family: str | None = None,
        vehicle=None,
        scenario=None,
        key: int | None = None,
    ):
        """Write ``gains.json`` and ``history.csv`` into ``folder``.

        With ``family`` (one of :data:`hsvjax.tuning.FAMILY_NAMES`) and ``vehicle`` (the design
        vehicle), ``gains.json`` is a self-describing gains file (:func:`hsvjax.tuning.save_gains`:
        family, bounds and free gains of ``space``, ``scenario``, ``key``, the vehicle and the
        versions) that :func:`hsvjax.tuning.load_gains` rebuilds into the controller. Without
        them it holds the gains and the run's numbers, plus the bounds and free gains of ``space``
        when given. Either way it records the method, costs, evaluations, wall time and why the run
        stopped."""
        os.makedirs(folder, exist_ok=True)
        run = dict(
            method=self.method,
            cost=_json_number(self.cost),
            initial_cost=_json_number(self.initial_cost),
            initial_gains_cost=_json_number(self.initial_gains_cost),
            n_bad_gradients=self.n_bad_gradients,
            n_evals=self.n_evals,
            wall_s=self.wall,
            stopped=self.stopped,
        )
        path = os.path.join(folder, "gains.json")
        if family is not None:
            if vehicle is None:
                raise ValueError(
                    "TuningResult.save(family=...) also needs vehicle= (the design vehicle), so "
                    "that load_gains can rebuild the controller."
                )
            from .families import save_gains

            save_gains(
                path,
                family,
                self.gains,
                vehicle,
                space=space,
                scenario=scenario,
                key=key,
                extra=run,
            )
        else:
            data = dict(run, gains={k: np.asarray(v).tolist() for k, v in self.gains.items()})
            if space is not None:
                data["bounds"] = {k: list(b) for k, b in space.bounds.items()}
                data["free"] = list(space.free)
            with _atomic(path) as f:
                json.dump(data, f, indent=2)
        self.history.save_csv(os.path.join(folder, "history.csv"))


def _json_number(x):
    """A float for JSON, or None where it is not finite (JSON has no NaN)."""
    x = float(x)
    return x if math.isfinite(x) else None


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


def _count(name: str, value, minimum: int) -> int:
    """``value`` as an int >= ``minimum``; ``TypeError``/``ValueError`` saying what to pass."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name} must be an integer, got {value!r} ({type(value).__name__}).")
    if value < minimum:
        raise ValueError(f"{name} must be at least {minimum}, got {value}.")
    return int(value)


def _positive_number(name: str, value, *, allow_zero: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TypeError(f"{name} must be a number, got {value!r} ({type(value).__name__}).")
    v = float(value)
    if not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        raise ValueError(
            f"{name} must be a finite number {'>= 0' if allow_zero else '> 0'}, got {value!r}."
        )
    return v


# ---- checkpoints --------------------------------------------------------------------------------

_CHECKPOINT_FORMAT = "hsvjax-tuning-checkpoint/1"


def _key_data(key) -> list:
    try:
        data = jax.random.key_data(key)
    except (TypeError, ValueError):
        data = key
    return np.asarray(data).ravel().tolist()


def _fingerprint(problem, opt_state, params, key, resample, line_search) -> dict:
    """What a checkpoint must agree on to be resumed: the free gains (names, shapes, bounds), the
    optimiser state's structure, the key and the objective's sampling."""
    leaves, treedef = jax.tree_util.tree_flatten(opt_state)
    return dict(
        free=list(problem.space.free),
        shapes={k: list(np.shape(v)) for k, v in params.items()},
        bounds={k: list(problem.space.bounds[k]) for k in problem.space.free},
        optimizer_state=str(treedef),
        optimizer_leaves=[[list(np.shape(x)), str(np.asarray(x).dtype)] for x in leaves],
        key=_key_data(key),
        resample=bool(resample),
        line_search=bool(line_search),
    )


def _json_float(x):
    x = float(x)
    return x if math.isfinite(x) else repr(x)  # "inf"/"nan": strict JSON, read back by float()


def _write_checkpoint(
    path,
    fingerprint,
    it,
    params,
    opt_state,
    best,
    since_best,
    n_bad,
    hist,
    initial_cost,
    initial_gains_cost,
):
    """Everything the loop needs to go on, in one ``.npz`` written to a temporary file in the same
    folder and renamed over ``path`` (a reader never sees half a checkpoint)."""
    leaves = jax.tree_util.tree_leaves(opt_state)
    meta = dict(
        format=_CHECKPOINT_FORMAT,
        fingerprint=fingerprint,
        iterations=int(it),
        best_cost=_json_float(best[0]),
        since_best=int(since_best),
        n_bad_gradients=int(n_bad),
        initial_cost=None if initial_cost is None else _json_float(initial_cost),
        initial_gains_cost=_json_float(initial_gains_cost),
        history=dict(
            cost=[_json_float(c) for c in hist.cost],
            grad_norm=[_json_float(c) for c in hist.grad_norm],
            gains=[{k: np.asarray(v).tolist() for k, v in g.items()} for g in hist.gains],
            wall=list(map(float, hist.wall)),
            best_cost=[_json_float(c) for c in hist.best_cost],
            evals=list(map(int, hist.evals)),
        ),
    )
    arrays = {f"state_{i}": np.asarray(x) for i, x in enumerate(leaves)}
    arrays.update({f"params.{k}": np.asarray(v) for k, v in params.items()})
    arrays.update({f"best.{k}": np.asarray(v) for k, v in best[1].items()})
    with _atomic(path, "wb") as f:
        np.savez(f, meta=np.asarray(json.dumps(meta)), **arrays)


def _read_checkpoint(path, fingerprint, opt_state_template, params_template):
    """``(iterations, params, opt_state, best, since_best, n_bad, history, initial_cost,
    initial_gains_cost)`` from a checkpoint of this problem; ``ValueError`` naming what differs."""
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            arrays = {k: z[k] for k in z.files if k != "meta"}
    except (OSError, ValueError, KeyError, EOFError) as err:
        raise ValueError(
            f"tuning checkpoint {path} cannot be read ({err}); delete it to start again."
        ) from None
    if meta.get("format") != _CHECKPOINT_FORMAT:
        raise ValueError(
            f"{path} is not a tuning checkpoint of this version (format {meta.get('format')!r})."
        )
    old = meta["fingerprint"]
    diff = sorted(k for k in set(old) | set(fingerprint) if old.get(k) != fingerprint.get(k))
    if diff:
        raise ValueError(
            f"tuning checkpoint {path} belongs to another run: {', '.join(diff)} differ. Resume "
            "with the same problem, optimiser and key, or start again without resume=True."
        )
    leaves, treedef = jax.tree_util.tree_flatten(opt_state_template)
    state = jax.tree_util.tree_unflatten(
        treedef,
        [
            jnp.asarray(arrays[f"state_{i}"], dtype=jnp.asarray(x).dtype)
            for i, x in enumerate(leaves)
        ],
    )
    params = {k: jnp.asarray(arrays[f"params.{k}"], dtype=float) for k in params_template}
    best_params = {k: jnp.asarray(arrays[f"best.{k}"], dtype=float) for k in params_template}
    h = meta["history"]
    hist = History(
        cost=[float(c) for c in h["cost"]],
        grad_norm=[float(c) for c in h["grad_norm"]],
        gains=[{k: np.asarray(v) for k, v in g.items()} for g in h["gains"]],
        wall=[float(c) for c in h["wall"]],
        best_cost=[float(c) for c in h["best_cost"]],
        evals=[int(c) for c in h["evals"]],
    )
    ic = meta["initial_cost"]
    return (
        int(meta["iterations"]),
        params,
        state,
        (float(meta["best_cost"]), best_params),
        int(meta["since_best"]),
        int(meta["n_bad_gradients"]),
        hist,
        None if ic is None else float(ic),
        float(meta["initial_gains_cost"]),
    )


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
    checkpoint=None,
    checkpoint_every: int = 1,
    resume: bool = False,
    interruptible: bool = False,
) -> TuningResult:
    """Minimise ``problem`` over its free gains.

    Arguments:
        problem: a :class:`Problem`.
        optimizer: an ``optax.GradientTransformation`` on the unconstrained parameters (O(1):
            logits or logs of the gains); default :func:`default_optimizer` (Adam, 0.1, clipped).
            ``optax.lbfgs()`` (a line search) needs a fixed objective, so ``resample`` must be False.
        steps: maximum number of iterations (one gradient evaluation each; a line search adds its
            own evaluations), at least 1; a resumed run counts the checkpoint's iterations in.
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
        checkpoint: a file path (``.npz``): every ``checkpoint_every`` iterations, and when the run
            ends or is interrupted, the loop's whole state (parameters, optimiser state, best gains
            and cost, history) is written there atomically (a temporary file renamed over it).
        resume: go on from ``checkpoint`` (which must exist and belong to the same free gains,
            bounds, optimiser structure and key; ``ValueError`` naming what differs), skipping the
            random starts it already made.
        interruptible: a ``KeyboardInterrupt`` (Ctrl-C) stops the loop like ``max_wall`` does: the
            result holds the best gains so far with ``stopped="interrupted"`` (and the checkpoint is
            written). By default the interrupt propagates, after writing the checkpoint.

    Non-finite gradient entries are set to zero (so one bad ensemble member cannot poison an
    update) and counted in ``TuningResult.n_bad_gradients``. Raises ``FloatingPointError`` when the
    objective is not finite at the starting gains, ``TypeError``/``ValueError`` for counts that are
    not positive integers (``steps``, ``patience``, ``checkpoint_every``; ``starts`` >= 0).

    Returns a :class:`TuningResult` with the best gains seen (not the last).
    """
    opt = default_optimizer() if optimizer is None else optimizer
    if not isinstance(opt, optax.GradientTransformation):
        raise TypeError(
            f"optimizer must be an optax.GradientTransformation (e.g. optax.adam(0.1)), got {opt!r}."
        )
    if not isinstance(problem, Problem):
        raise TypeError(
            f"optimize(problem, ...): problem must be a tuning Problem, got {problem!r}."
        )
    steps = _count("steps", steps, 1)
    patience = _count("patience", patience, 1)
    starts = _count("starts", starts, 0)
    checkpoint_every = _count("checkpoint_every", checkpoint_every, 1)
    rel_tol = _positive_number("rel_tol", rel_tol, allow_zero=True)
    if max_wall is not None:
        max_wall = _positive_number("max_wall", max_wall)
    if resume and checkpoint is None:
        raise ValueError("resume=True needs checkpoint=PATH (the file an earlier run wrote).")
    if resume and not os.path.isfile(checkpoint):
        raise FileNotFoundError(
            f"resume=True but there is no checkpoint at {checkpoint}; run without resume to "
            "start one."
        )
    key = jax.random.key(0) if key is None else key
    params = problem.space.params() if params is None else params
    _check_params(problem.space, params)
    line_search = _uses_value_fn(opt, params)
    if line_search and resample:
        raise ValueError(
            "A line-search optimiser (e.g. optax.lbfgs) needs a fixed objective: use "
            "resample=False, or a first-order optimiser such as optax.adam."
        )
    state = opt.init(params)
    fingerprint = _fingerprint(problem, state, params, key, resample, line_search)
    initial_gains_cost = float("nan")
    hist = History()
    best = (math.inf, params)
    since_best = n_bad = i0 = 0
    initial_cost = None
    stopped = "steps"
    interrupted = False
    pre_cost = math.inf
    if resume:
        (i0, params, state, best, since_best, n_bad, hist, initial_cost, initial_gains_cost) = (
            _read_checkpoint(checkpoint, fingerprint, state, params)
        )
        pre_cost = min(hist.best_cost, default=math.inf)
    elif starts > 0:
        try:
            pre = random_search(
                problem,
                starts,
                jax.random.fold_in(key, 2**31 - 1),
                ranges=start_ranges,
                progress=False,
                eval_key=key,
            )
            c0 = evaluate(problem, problem.space.gains(params), key)
            initial_gains_cost = c0
            hist = pre.history
            pre_cost = pre.cost
            if pre.cost < c0:
                params = problem.space.params({k: jnp.asarray(v) for k, v in pre.gains.items()})
                state = opt.init(params)
        except KeyboardInterrupt:
            if not interruptible:
                raise
            interrupted = True

    mode = arrays = static = None
    _step = _step_line_search if line_search else _step_first_order
    bar = _progress(steps - i0, "tuning", progress and not interrupted)
    t_start = time.perf_counter()

    def save(it):
        if checkpoint is not None:
            _write_checkpoint(
                checkpoint,
                fingerprint,
                it,
                params,
                state,
                best,
                since_best,
                n_bad,
                hist,
                initial_cost,
                initial_gains_cost,
            )

    done = i0  # gradient iterations recorded (the checkpoint's count)
    try:
        for i in range(i0, steps if not interrupted else i0):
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
            new_params, new_state, value, gnorm, bad, evals = out
            value, gnorm, bad = float(value), float(gnorm), int(bad)
            evals = int(evals) + int(line_search and i == 0)
            gains_now = _numpy_gains(problem.space.gains(params))
            dt = time.perf_counter() - t0
            if initial_cost is None and not math.isfinite(value):
                raise FloatingPointError(
                    "the objective is not finite at the starting gains; check the "
                    "initial gains and the scenario (a departure should give a "
                    "finite penalty)."
                )
            with _hold_sigint():  # one iteration is recorded whole (a Ctrl-C waits for it)
                if initial_cost is None:
                    initial_cost = value
                    if starts == 0 and not math.isfinite(initial_gains_cost):
                        initial_gains_cost = value
                n_bad += bad
                hist.cost.append(value)
                hist.grad_norm.append(gnorm)
                hist.gains.append(gains_now)
                hist.wall.append(dt)
                hist.evals.append(evals)
                finite = math.isfinite(value)
                significant = finite and (
                    not math.isfinite(best[0]) or value < best[0] - rel_tol * abs(best[0])
                )
                if finite and value < best[0]:
                    best = (value, params)
                since_best = 0 if significant else since_best + 1
                hist.best_cost.append(min(best[0], pre_cost))
                params, state = new_params, new_state
                done = i + 1
            if bar is not None:
                bar.update(1)
                bar.set_postfix(cost=f"{value:.4g}", best=f"{best[0]:.4g}", gnorm=f"{gnorm:.2g}")
            if checkpoint is not None and (done - i0) % checkpoint_every == 0:
                save(done)
            if since_best >= patience:
                stopped = f"no improvement for {patience} iterations"
                break
            if max_wall is not None and time.perf_counter() - t_start > max_wall:
                stopped = "wall-time limit"
                break
    except KeyboardInterrupt:
        interrupted = True
        if not interruptible:
            save(done)
            raise
    finally:
        if bar is not None:
            bar.close()
    if interrupted:
        stopped = "interrupted"
    save(done)
    best_gains = problem.space.gains(best[1])
    return TuningResult(
        gains=_numpy_gains(best_gains),
        cost=best[0],
        initial_cost=float("nan") if initial_cost is None else initial_cost,
        history=hist,
        ctrl=problem.space.apply_fn(problem.ctrl, best_gains),
        n_evals=len(hist.cost),
        wall=time.perf_counter() - t_start,
        method="gradient",
        stopped=stopped,
        n_bad_gradients=n_bad,
        gradient=mode,
        initial_gains_cost=initial_gains_cost,
    )


@contextlib.contextmanager
def _hold_sigint():
    """Hold back SIGINT (Ctrl-C) inside the block and deliver it after (to the handler that was
    there). Only in the main thread, where Python handles signals."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    got = []
    try:
        old = signal.signal(signal.SIGINT, lambda *a: got.append(a))
    except (ValueError, OSError):  # e.g. an embedded interpreter without signal handling
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)
        if got:
            signal.raise_signal(signal.SIGINT)


def _check_params(space: GainSpace, params) -> None:
    if not isinstance(params, dict) or set(params) != set(space.free):
        got = sorted(params) if isinstance(params, dict) else type(params).__name__
        raise ValueError(
            f"params must be the unconstrained parameters of the free gains {list(space.free)} "
            f"(space.params(...)), got {got}."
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
    holds every sample in order (``best_cost`` is the running best).

    Raises ``TypeError``/``ValueError`` when ``n_samples`` or ``batch`` is not a positive integer,
    and ``ValueError`` for a ``ranges`` name that is not a gain of the space (ranges of gains
    that are not free are allowed and unused, so one table serves any choice of free gains)."""
    n_samples = _count("n_samples", n_samples, 1)
    batch = _count("batch", batch, 1)
    if ranges is not None:
        problem.space._check(ranges, "range", "random_search")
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
    """The objective at explicit gains (jitted; e.g. to validate tuned gains on a held-out ensemble).
    ``gains``: ``{name: value}`` for all or some gains of the space (the rest initial); a name that
    is not a gain of the space raises ``ValueError`` listing the valid ones."""
    if not isinstance(gains, dict):
        raise TypeError(f"evaluate(problem, gains): gains must be a dict by name, got {gains!r}.")
    problem.space._check(gains, where="evaluate")
    arrays, static = eqx.partition(problem, eqx.is_array)
    return float(
        _evaluate_one(
            {k: jnp.asarray(v, dtype=float) for k, v in gains.items()}, arrays, static, key
        )
    )
