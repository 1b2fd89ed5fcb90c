"""Statistics of sweep outputs (the robustness thesis §5.1.2) and exact local sensitivities.

* :func:`summary` — mean, sample standard deviation and the two-sided Student-t confidence
  interval of the mean, ``mean ± t_{(1+level)/2, N-1} s / sqrt(N)`` (the robustness thesis eq. 5.3; we use the
  usual N − 1 degrees of freedom, the thesis writes N — indistinguishable at N ≥ 3000).
* :func:`within_bands` — share of runs whose output is within ±5/10/20 % of the nominal run.
* :func:`regression` — ordinary least squares of an output on the uncertain inputs with an
  intercept (eqs. 5.4–5.10): β̂ = (AᵀA)⁻¹Aᵀy, MSE = yᵀ(I − H)y / (N − (k+1)), C = MSE (AᵀA)⁻¹,
  standard errors √C_jj, t = β̂/SE, two-sided p-values, CIs β̂ ± t_{(1+level)/2, N−k−1} SE; an input
  is *significant* when its CI excludes 0. (Computed with a QR factorisation, not an explicit
  inverse.)
* :func:`ad_sensitivities` — d(output)/d(input) at the nominal vehicle by reverse-mode automatic
  differentiation through the trim and the closed-loop simulation, in the regression's units, and
  :func:`compare` puts both side by side.

Every function takes either a :class:`hsvjax.SweepResult` and an output/parameter name, or plain
arrays. Failed runs (and NaN values) are excluded and *counted* in the returned objects
(``n_failed``), never averaged in.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.stats

from ._dynamics import as_saturation
from ._simulate import simulate
from ._sweep_store import _VARS
from .uncertainty import apply_inputs


def _output(data, name, ok_only=True):
    """(values of successful runs, number excluded, number of runs) from a SweepResult or array."""
    if hasattr(data, "values") and hasattr(data, "ok"):
        v = np.asarray(data[name], dtype=float)
        keep = np.asarray(data.ok) & np.isfinite(v)
        return v[keep], keep, int(v.size)
    v = np.asarray(data if name is None else data[name], dtype=float)
    keep = np.isfinite(v)
    return v[keep], keep, int(v.size)


@dataclasses.dataclass(frozen=True)
class Summary:
    """``mean``, ``std`` (sample, N − 1), ``ci`` (low, high) of the mean at ``level``, ``n`` runs
    used, ``n_failed`` runs excluded (failed or non-finite), ``n_total``, ``min``, ``max``."""

    name: str
    mean: float
    std: float
    ci: tuple
    level: float
    n: int
    n_failed: int
    n_total: int
    min: float
    max: float

    def row(self, digits=4):
        return (
            f"{self.name}: mean {self.mean:.{digits}f}, std {self.std:.{digits}f}, "
            f"{100 * self.level:g}% CI [{self.ci[0]:.{digits}f}, {self.ci[1]:.{digits}f}], "
            f"n = {self.n} ({self.n_failed} failed of {self.n_total})"
        )


def summary(data, name: str | None = None, *, level: float = 0.95) -> Summary:
    """Mean, standard deviation and Student-t confidence interval of ``data[name]`` (a
    SweepResult output such as ``"gamma_final"``, or an array with ``name=None``)."""
    v, _, total = _output(data, name)
    n = v.size
    if n < 2:
        raise ValueError(f"summary({name!r}): needs at least 2 successful runs, got {n}.")
    mean, std = float(np.mean(v)), float(np.std(v, ddof=1))
    half = float(scipy.stats.t.ppf(0.5 * (1 + level), n - 1)) * std / np.sqrt(n)
    return Summary(
        name or "value",
        mean,
        std,
        (mean - half, mean + half),
        level,
        n,
        total - n,
        total,
        float(np.min(v)),
        float(np.max(v)),
    )


@dataclasses.dataclass(frozen=True)
class Bands:
    """Share of runs within ±``bands`` (relative) of ``nominal``: ``share`` over the successful
    runs, ``share_all`` over every run (a failed run counts as outside); ``n``, ``n_failed``."""

    name: str
    nominal: float
    bands: tuple
    share: tuple
    share_all: tuple
    n: int
    n_failed: int


def within_bands(
    data, name: str | None = None, *, nominal: float | None = None, bands=(0.05, 0.10, 0.20)
) -> Bands:
    """Share of runs with ``|y − y_nom| <= b |y_nom|`` for each ``b`` of ``bands`` (the robustness thesis
    Table 5.3). ``nominal`` defaults to the sweep's nominal run."""
    v, _, total = _output(data, name)
    if nominal is None:
        if not hasattr(data, "nominal_value"):
            raise ValueError("within_bands: give nominal= for plain arrays.")
        nominal = data.nominal_value(name)
    nominal = float(nominal)
    inside = [np.abs(v - nominal) <= b * abs(nominal) for b in bands]
    share = tuple(float(np.mean(i)) if v.size else float("nan") for i in inside)
    share_all = tuple(float(np.sum(i)) / total for i in inside)
    return Bands(
        name or "value", nominal, tuple(bands), share, share_all, int(v.size), total - int(v.size)
    )


@dataclasses.dataclass(frozen=True)
class Regression:
    """OLS of ``output`` on ``names`` (+ intercept, first). Arrays over ``("intercept",) + names``:
    ``coef``, ``se``, ``t``, ``p``, ``ci_low``, ``ci_high``, ``significant`` (CI excludes 0).
    ``mse`` (σ̂²), ``dof`` = N − k − 1, ``r2``, ``n`` runs used, ``n_failed`` excluded, ``cov``."""

    output: str
    names: tuple
    coef: np.ndarray
    se: np.ndarray
    t: np.ndarray
    p: np.ndarray
    ci_low: np.ndarray
    ci_high: np.ndarray
    significant: np.ndarray
    mse: float
    dof: int
    r2: float
    level: float
    n: int
    n_failed: int
    cov: np.ndarray

    def table(self, significant_only: bool = True, digits: int = 4) -> str:
        """A text table (the robustness thesis Tables 5.4/5.6 form) of the (significant) slopes."""
        w = max(len(s) for s in self.names + ("input",))
        lines = [f"{'input':<{w}}  {'coef':>11} {'SE':>10} {'CI low':>11} {'CI high':>11} {'p':>9}"]
        for j, nm in enumerate(("intercept",) + self.names):
            if j == 0 or (significant_only and not self.significant[j]):
                continue
            lines.append(
                f"{nm:<{w}}  {self.coef[j]:11.{digits}g} {self.se[j]:10.3g} {self.ci_low[j]:11.{digits}g} "
                f"{self.ci_high[j]:11.{digits}g} {self.p[j]:9.2g}"
            )
        return "\n".join(lines)

    def slope(self, name):
        return float(self.coef[1 + self.names.index(name)])


def regression(
    data, output: str | None = None, inputs=None, *, level: float = 0.95, y=None
) -> Regression:
    """Linear regression sensitivities of ``output`` on the uncertain ``inputs`` (default: every
    parameter of the sweep), the robustness thesis eqs. 5.4–5.10 (see the module docstring).

    ``data`` is a SweepResult, or a matrix ``(N, k)`` of inputs with the outputs in ``y`` (then
    ``inputs`` are the column names)."""
    if hasattr(data, "params"):
        names = tuple(inputs or data.param_names)
        X = np.column_stack([np.asarray(data[nm], dtype=float) for nm in names])
        yy = np.asarray(data[output], dtype=float)
        keep = np.asarray(data.ok) & np.isfinite(yy) & np.all(np.isfinite(X), axis=1)
    else:
        X = np.asarray(data, dtype=float)
        yy = np.asarray(y, dtype=float)
        names = tuple(inputs or (f"x{j}" for j in range(X.shape[1])))
        keep = np.isfinite(yy) & np.all(np.isfinite(X), axis=1)
    total = yy.size
    X, yy = X[keep], yy[keep]
    n, k = X.shape
    if n <= k + 1:
        raise ValueError(f"regression: {n} usable runs for {k} inputs + intercept; need more runs.")
    A = np.column_stack([np.ones(n), X])
    Q, R = np.linalg.qr(A)
    coef = np.linalg.solve(R, Q.T @ yy)
    resid = yy - A @ coef
    dof = n - (k + 1)
    mse = float(resid @ resid) / dof
    Rinv = np.linalg.solve(R, np.eye(k + 1))
    cov = mse * (Rinv @ Rinv.T)
    se = np.sqrt(np.diag(cov))
    with np.errstate(divide="ignore", invalid="ignore"):
        t = coef / se
    p = 2.0 * scipy.stats.t.sf(np.abs(t), dof)
    tq = float(scipy.stats.t.ppf(0.5 * (1 + level), dof))
    lo, hi = coef - tq * se, coef + tq * se
    ss_tot = float(np.sum((yy - yy.mean()) ** 2))
    r2 = 1.0 - float(resid @ resid) / ss_tot if ss_tot > 0 else float("nan")
    return Regression(
        output or "y",
        names,
        coef,
        se,
        t,
        p,
        lo,
        hi,
        (lo > 0) | (hi < 0),
        mse,
        dof,
        r2,
        level,
        n,
        total - n,
        cov,
    )


# ---- exact local sensitivities ------------------------------------------------------------------


def _final_outputs(x, veh, ctrl, scenario, inputs, bases, opts):
    import jax.numpy as jnp

    res = simulate(apply_inputs(inputs, veh, x), ctrl, scenario, **dict(opts))
    return jnp.stack([_VARS[b][0](res)[-1] for b in bases]), res.result._value


def _jit(fn):
    import equinox as eqx

    return eqx.filter_jit(fn)


_JITS = {}


def _compiled(mode="reverse"):
    """(forward function, Jacobian function), compiled once per process and reused."""
    if mode not in _JITS:
        import jax

        jac = jax.jacrev if mode == "reverse" else jax.jacfwd
        _JITS[mode] = (
            _jit(_final_outputs),
            _jit(lambda x, *a: jac(lambda z: _final_outputs(z, *a)[0])(x)),
        )
    return _JITS[mode]


def _gradient_mode(gradient, mode, n_inputs):
    """(diffrax adjoint or None for diffrax's default, "forward"/"reverse") of a gradient mode of
    :mod:`hsvjax.tuning` (or of the deprecated ``mode`` string)."""
    import warnings

    import diffrax

    from .tuning.gradients import AbstractGradientMode, Forward, Reverse

    if mode is not None:
        if gradient is not None:
            raise ValueError(
                "ad_sensitivities: give gradient= (mode= is its old spelling), not both."
            )
        if mode not in ("reverse", "forward"):
            raise ValueError(
                f"ad_sensitivities: mode must be 'reverse' or 'forward', got {mode!r}; better, give "
                "gradient=hj.tuning.Reverse() or hj.tuning.Forward()."
            )
        warnings.warn(
            f"ad_sensitivities(mode={mode!r}) is deprecated: give gradient=hj.tuning."
            f"{'Forward' if mode == 'forward' else 'Reverse'}().",
            DeprecationWarning,
            stacklevel=3,
        )
        gradient = Forward() if mode == "forward" else Reverse()
    gradient = Reverse() if gradient is None else gradient
    if not isinstance(gradient, AbstractGradientMode):
        raise TypeError(
            "ad_sensitivities: gradient must be hj.tuning.Reverse(), hj.tuning.Forward() or "
            f"hj.tuning.Auto(), got {gradient!r}."
        )
    gradient = gradient.resolve(n_inputs)
    if isinstance(gradient, Forward):
        return diffrax.ForwardMode(), "forward"
    if isinstance(gradient, Reverse) and gradient.checkpoints is not None:
        return diffrax.RecursiveCheckpointAdjoint(checkpoints=int(gradient.checkpoints)), "reverse"
    return None, "reverse"


def ad_sensitivities(
    veh,
    ctrl,
    scenario,
    model,
    outputs=("gamma_final", "mach_final"),
    *,
    at=None,
    saturation=None,
    rtol: float = 1e-7,
    atol: float = 1e-7,
    max_steps: int = 100_000,
    gradient=None,
    mode: str | None = None,
) -> dict:
    """d(output)/d(input) of the closed loop at the nominal inputs of ``model`` (or ``at``, a row
    of values), by ``jax.jacrev`` through the trim and the simulation; the outputs are the sweep's
    (``"gamma_final"`` in deg, ``"mach_final"``, ... of :data:`hsvjax._sweep.VARIABLES`).

    Returns ``{output: array (k,)}`` over ``model.names``, in the units of :func:`regression`'s
    slopes. ``saturation`` as :func:`hsvjax.simulate` takes it: with ``hj.HardClip()`` (the default)
    the derivative through a saturated actuator is zero (the true derivative of that plant); pass
    ``hj.SmoothClip()`` for the smoothed plant. Raises
    ``RuntimeError`` when the run at that point is not successful. ``gradient``: the tuner's
    gradient modes, :class:`hsvjax.tuning.Reverse` (the default; ``jax.jacrev`` with diffrax's
    checkpointed adjoint, ``Reverse(checkpoints=n)`` to store ``n`` steps),
    :class:`hsvjax.tuning.Forward` (``jax.jacfwd`` with ``diffrax.ForwardMode``; one tangent per
    input) or :class:`hsvjax.tuning.Auto` (chosen by the number of inputs). ``mode="reverse"`` /
    ``"forward"`` is the deprecated spelling. Compiling the reverse pass through a closed-loop
    simulation is the slow part of a first call; later calls reuse it.
    """
    import jax.numpy as jnp
    import numpy as np

    bases = tuple(o[:-6] if o.endswith("_final") else o for o in outputs)
    for b in bases:
        if b not in _VARS:
            raise ValueError(f"ad_sensitivities: unknown output {b!r}; choose from {tuple(_VARS)}.")
    x0 = model.nominal() if at is None else jnp.asarray(at, dtype=jnp.float64)
    adjoint, mode = _gradient_mode(gradient, mode, int(np.size(x0)))
    opts = (
        ("saturation", as_saturation("hard" if saturation is None else saturation, "stats")),
        ("rtol", float(rtol)),
        ("atol", float(atol)),
        ("max_steps", int(max_steps)),
    )
    if adjoint is not None:
        opts = opts + (("adjoint", adjoint),)
    f, jac = _compiled(mode)
    _, code = f(x0, veh, ctrl, scenario, model.inputs, bases, opts)
    if int(code) != 0:
        raise RuntimeError(
            "ad_sensitivities: the run at this point is not successful; no derivative there."
        )
    J = np.asarray(jac(x0, veh, ctrl, scenario, model.inputs, bases, opts))
    return {o: J[i] for i, o in enumerate(outputs)}


def compare(reg: Regression, ad: np.ndarray) -> str:
    """A text table: regression slope with its CI beside the AD derivative, per input, and
    whether the AD value falls inside the regression CI."""
    w = max(len(s) for s in reg.names + ("input",))
    lines = [
        f"{'input':<{w}}  {'regression':>11} {'CI low':>11} {'CI high':>11} {'AD':>11}  in CI  sig."
    ]
    for j, nm in enumerate(reg.names):
        a = float(ad[j])
        inside = reg.ci_low[j + 1] <= a <= reg.ci_high[j + 1]
        lines.append(
            f"{nm:<{w}}  {reg.coef[j + 1]:11.4g} {reg.ci_low[j + 1]:11.4g} {reg.ci_high[j + 1]:11.4g} "
            f"{a:11.4g}  {'yes' if inside else 'no ':>5}  {'*' if reg.significant[j + 1] else ''}"
        )
    return "\n".join(lines)
