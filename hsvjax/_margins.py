"""Stability margins of loop transfers: classical gain/phase/delay margins, disk margins, modes.

All functions take a loop transfer ``L`` in the negative-feedback convention (as python-control's
``stability_margins`` and ``disk_margins``; :func:`hsvjax.loop_transfer` builds one for a
controller) and a frequency grid ``omega`` (rad/s), and work on one model or a batch (leading
axes on the matrices, e.g. an ensemble of vehicles: one vmapped call).

* :func:`stability_margins` (SISO) — gain margin (the crossing of the negative real axis whose
  gain margin is nearest 1 in log, as python-control), phase margin (deg; the gain crossover
  with the smallest ``|PM|``; phase crossings include the ends of the Nyquist plot, ``w = 0``
  where ``L(0)`` is finite and negative and ``w = inf`` where ``D < 0``), delay margin (s; the smallest delay that brings a gain crossover to
  -180 deg) and the stability margin ``min |1 + L|``. Crossings are bracketed on the grid and
  refined by bisection on the exact response; derivatives come from one implicit-function (Newton)
  step at the refined frequency, so they are exact where the crossing is simple.
* :func:`disk_margins` (SISO) — the disk margin ``alpha = 1 / max_w |S + (skew - 1)/2|`` with the
  skew of python-control's ``disk_margins`` (0: balanced, 1: ``S``, -1: ``T``) and the disk-based
  gain (dB) and phase (deg) margins; the peak is refined between grid points
  (``refine=False``: the grid minimum, python-control's value). :func:`smooth_disk_margin` is a
  log-sum-exp lower bound for tuning.
* :func:`loop_margins`, :func:`loop_disk_margins` — loop-at-a-time margins of a MIMO loop (each
  channel with the others closed).
* the damping of every mode (:func:`hsvjax.modal_damping`, :func:`hsvjax.flexible_mode_damping`)
  is in :mod:`hsvjax._modes`.

Units: rad/s, degrees for phases, dB for disk gain margins, seconds for delays.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _linalg
from ._frequency import (
    _as_linear,
    _batched,
    _state_scale,
    default_frequencies,
)
from ._loops import loop_at_a_time

__all__ = [
    "DiskMargins",
    "Margins",
    "disk_gain_phase",
    "disk_margins",
    "loop_disk_margins",
    "loop_margins",
    "smooth_disk_margin",
    "smooth_min",
    "stability_margins",
]

_N_CANDIDATES = 16
_N_BISECT = 48


class Margins(eqx.Module):
    """Classical margins of a SISO loop (leading axes for a batch). ``gain_margin`` is a ratio
    (``inf`` when the loop never crosses the negative real axis), ``phase_margin`` deg (``inf``
    without a gain crossover), ``delay_margin`` s, ``stability_margin`` ``min |1 + L|`` over the interior local minima on
    the grid (``inf`` when ``|1 + L|`` has none, as python-control); ``w_pc``,
    ``w_gc``, ``w_ms`` the frequencies (rad/s; NaN where there is no crossing; ``w_pc`` is 0 or
    ``inf`` for a crossing at an end of the Nyquist plot)."""

    gain_margin: jax.Array
    phase_margin: jax.Array
    delay_margin: jax.Array
    stability_margin: jax.Array
    w_pc: jax.Array
    w_gc: jax.Array
    w_ms: jax.Array

    @property
    def gain_margin_db(self):
        return 20.0 * jnp.log10(self.gain_margin)


class DiskMargins(eqx.Module):
    """Disk margin ``alpha``, disk-based gain margin (dB) and phase margin (deg) and the frequency
    of the worst point (rad/s), as python-control's ``disk_margins``."""

    disk_margin: jax.Array
    gain_margin_db: jax.Array
    phase_margin: jax.Array
    omega: jax.Array


def _check_siso(A, B, C, what):
    if B.shape[-1] != 1 or C.shape[-2] != 1:
        raise ValueError(
            f"{what} needs a SISO loop (1 input, 1 output), got {C.shape[-2]} x "
            f"{B.shape[-1]}; use loop_margins / loop_disk_margins for MIMO loops "
            "(loop at a time) or hsvjax.loop_at_a_time."
        )


def _grid(sys, omega):
    if omega is None:
        try:
            omega = default_frequencies(sys, 2000)
        except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError) as err:
            raise ValueError(
                "Pass a frequency grid `omega` (rad/s) under jit/vmap/grad: the "
                "default grid needs concrete matrices."
            ) from err
    omega = jnp.asarray(omega, dtype=float)
    if omega.ndim != 1 or omega.shape[0] < 3:
        raise ValueError(
            f"omega must be a 1-D grid of at least 3 frequencies (rad/s), got shape {omega.shape}."
        )
    return omega


def _siso_fn(A, B, C, D, sx):
    A = A * (sx[None, :] / sx[:, None])
    B = (B / sx[:, None]).astype(complex)[:, 0]
    C = (C * sx[None, :])[0]
    eye = jnp.eye(A.shape[-1])

    def L(w):
        return C @ _linalg.solve(1j * w * eye - A, B[:, None])[:, 0] + D[0, 0]

    return L


def _bisect(f, lo, hi):
    """Bisection in log-frequency of ``f`` (real) on each bracket ``[lo[i], hi[i]]``, one
    bracket after the other (``lax.map``: the linear solves inside stay unbatched)."""

    def one(bracket):
        lo, hi = bracket
        flo = f(lo)

        def body(_, state):
            lo, hi, flo = state
            mid = jnp.sqrt(lo * hi)
            fm = f(mid)
            left = jnp.sign(fm) == jnp.sign(flo)
            return (jnp.where(left, mid, lo), jnp.where(left, hi, mid), jnp.where(left, fm, flo))

        lo, hi, _ = jax.lax.fori_loop(0, _N_BISECT, body, (lo, hi, flo))
        return jnp.sqrt(lo * hi)

    return jax.lax.map(one, (lo, hi))


def _newton_ift(f, w):
    """One Newton step from the stopped root ``w``: same value, exact first derivatives of the
    root with respect to whatever ``f`` closes over (implicit-function theorem)."""
    w = jax.lax.stop_gradient(w)
    val, slope = jax.jvp(f, (w,), (jnp.ones_like(w),))
    slope = jnp.where(slope == 0, 1.0, slope)
    return w - val / jax.lax.stop_gradient(slope) + jax.lax.stop_gradient(val / slope)


def _crossings(f, f_search, omega, values):
    """Refined roots of ``f`` in the grid intervals where ``values`` changes sign (at most
    _N_CANDIDATES of them), found by bisection on ``f_search`` (the same function with stopped
    gradients) and finished by one implicit-function step on ``f``; returns ``(roots, valid)``."""
    s = jnp.sign(values)
    change = (s[:-1] * s[1:] < 0) | ((s[:-1] == 0) & (s[1:] != 0))
    (idx,) = jnp.nonzero(change, size=_N_CANDIDATES, fill_value=0)
    valid = change[idx] & (jnp.arange(_N_CANDIDATES) < jnp.sum(change))
    root = _bisect(f_search, omega[idx], omega[idx + 1])
    root = jax.vmap(lambda w: _newton_ift(f, w))(root)
    return root, valid


def _golden(f, lo, hi, n=60):
    """Minimiser of ``f`` on ``[lo, hi]`` (log-frequency golden section), stopped gradient."""
    g = (np.sqrt(5.0) - 1.0) / 2.0
    a, b = jnp.log(lo), jnp.log(hi)

    def body(_, ab):
        a, b = ab
        c, d = b - g * (b - a), a + g * (b - a)
        left = f(jnp.exp(c)) < f(jnp.exp(d))
        return jnp.where(left, a, c), jnp.where(left, d, b)

    a, b = jax.lax.fori_loop(0, n, body, (a, b))
    return jax.lax.stop_gradient(jnp.exp(0.5 * (a + b)))


def _end_crossings(A, B, C, D, sx, L, Ls):
    """Phase crossings at the ends of the Nyquist plot: ``(w, L(w), valid)`` for ``w = 0`` (valid
    where ``L(0) = D - C A^-1 B`` is finite, real and negative: ``A`` has no pole at the origin)
    and ``w = inf`` (valid where ``D < 0``). python-control's ``stability_margins`` counts the
    first (its crossings are the real roots ``w >= 0`` of ``Im L(jw)``), not the second."""
    n = A.shape[-1]
    if n:
        # a pole at (numerically) the origin: L(0) is infinite, not a crossing
        sv = _linalg.svdvals(A * (sx[None, :] / sx[:, None]))
        regular = sv[-1] > 1e-12 * sv[0]
    else:  # a static gain
        regular = jnp.asarray(True)
    L0s = Ls(0.0)
    ok0 = (
        regular
        & jnp.isfinite(L0s)
        & (jnp.real(L0s) < 0)
        & (jnp.abs(jnp.imag(L0s)) <= 1e-12 * jnp.abs(L0s))
    )
    # evaluated at 0 only where that is safe: no infinite derivative leaks into the gradients
    L0 = L(jnp.where(jax.lax.stop_gradient(ok0), 0.0, 1.0))
    # (1 stands in where invalid: a zero D would give 1/|D| an infinite derivative, and its zero
    # cotangent would turn into NaN gradients)
    L0 = jnp.where(ok0, L0, 1.0 + 0j)
    d = D[0, 0].astype(complex)
    ok_inf = jnp.isfinite(d) & (jnp.real(d) < 0)
    return (
        jnp.array([0.0, jnp.inf]),
        jnp.stack([L0, jnp.where(ok_inf, d, 1.0 + 0j)]),
        jnp.stack([ok0, ok_inf]),
    )


def _margins_core(A, B, C, D, sx, omega):
    L = _siso_fn(A, B, C, D, sx)
    sg = jax.lax.stop_gradient
    Ls = _siso_fn(sg(A), sg(B), sg(C), sg(D), sx)  # searches run without derivatives
    Lw = jax.vmap(Ls)(omega)
    # phase crossover: Im L = 0 on the negative real axis
    w_pc, ok_pc = _crossings(
        lambda w: jnp.imag(L(w)), lambda w: jnp.imag(Ls(w)), omega, jnp.imag(Lw)
    )
    L_pc = jax.vmap(L)(w_pc)
    ok_pc = (
        ok_pc & (jnp.real(L_pc) <= 0) & (jnp.abs(jnp.imag(L_pc)) <= 1e-6 * jnp.abs(L_pc) + 1e-300)
    )
    # the ends of the Nyquist plot: L(0) and L(inf) = D are real, so a negative one is a phase
    # crossing that no grid bracket shows (e.g. an open-loop unstable loop without an integrator)
    w_end, L_end, ok_end = _end_crossings(A, B, C, D, sx, L, Ls)
    w_pc = jnp.concatenate([w_pc, w_end])
    L_pc = jnp.concatenate([L_pc, L_end])
    ok_pc = jnp.concatenate([ok_pc, ok_end]) & (jnp.abs(L_pc) > 0)
    gm_all = 1.0 / jnp.abs(L_pc)
    score = jnp.where(ok_pc, jnp.abs(jnp.log(gm_all)), jnp.inf)
    k = jnp.argmin(score)
    any_pc = jnp.any(ok_pc)
    gm = jnp.where(any_pc, gm_all[k], jnp.inf)
    w_pc_sel = jnp.where(any_pc, w_pc[k], jnp.nan)
    # gain crossover: |L| = 1
    w_gc, ok_gc = _crossings(
        lambda w: jnp.log(jnp.abs(L(w))),
        lambda w: jnp.log(jnp.abs(Ls(w))),
        omega,
        jnp.log(jnp.abs(Lw)),
    )
    L_gc = jax.vmap(L)(w_gc)
    ang = jnp.degrees(jnp.angle(L_gc))
    pm_all = jnp.remainder(ang, 360.0) - 180.0
    k = jnp.argmin(jnp.where(ok_gc, jnp.abs(pm_all), jnp.inf))
    any_gc = jnp.any(ok_gc)
    pm = jnp.where(any_gc, pm_all[k], jnp.inf)
    w_gc_sel = jnp.where(any_gc, w_gc[k], jnp.nan)
    # delay margin: smallest delay that rotates a gain crossover onto -180 deg
    tau = jnp.remainder(jnp.radians(pm_all), 2.0 * jnp.pi) / w_gc
    dm = jnp.where(any_gc, jnp.min(jnp.where(ok_gc, tau, jnp.inf)), jnp.inf)
    # stability margin: min |1 + L| over the interior local minima of the grid, refined
    # (python-control counts interior stationary points only: none gives inf)
    dist = jnp.abs(1.0 + Lw)
    local = jnp.concatenate(
        [
            jnp.zeros(1, bool),
            (dist[1:-1] < dist[:-2]) & (dist[1:-1] <= dist[2:]),
            jnp.zeros(1, bool),
        ]
    )
    j = jnp.argmin(jnp.where(local, dist, jnp.inf))
    any_ms = jnp.any(local)
    lo = omega[jnp.maximum(j - 1, 0)]
    hi = omega[jnp.minimum(j + 1, omega.shape[0] - 1)]
    w_ms = _golden(lambda w: jnp.abs(1.0 + Ls(w)), lo, hi)
    better = jnp.abs(1.0 + Ls(w_ms)) <= dist[j]
    w_ms = jnp.where(better, w_ms, omega[j])
    sm = jnp.where(any_ms, jnp.abs(1.0 + L(w_ms)), jnp.inf)  # envelope theorem: exact gradient
    w_ms = jnp.where(any_ms, w_ms, jnp.nan)
    return Margins(
        gain_margin=gm,
        phase_margin=pm,
        delay_margin=dm,
        stability_margin=sm,
        w_pc=w_pc_sel,
        w_gc=w_gc_sel,
        w_ms=w_ms,
    )


def stability_margins(L, omega=None) -> Margins:
    """Gain, phase, delay and stability margins of a SISO loop ``L`` (negative-feedback
    convention), on one model or a batch.

    Arguments:
        L: a 1 x 1 :class:`hsvjax.Linearization` (e.g. :func:`hsvjax.loop_at_a_time` of a
            :func:`hsvjax.loop_transfer`), leading batch axes allowed.
        omega: the frequency grid (rad/s) that brackets the crossings; crossings closer together
            than one grid step may be missed, so make it dense near lightly damped modes
            (default: :func:`hsvjax.default_frequencies` with 2000 points, which needs concrete
            matrices — pass ``omega`` under jit/vmap/grad).

    Returns :class:`Margins`. The selection rules are python-control's ``stability_margins``;
    the delay margin is meaningful for a stable closed loop. Besides the crossings bracketed on
    the grid, ``w = 0`` is a phase crossing where ``L(0)`` is finite, real and negative (as
    python-control: e.g. an open-loop unstable loop without an integrator, ``w_pc = 0``), and
    ``w = inf`` where the feedthrough ``D`` is negative (``gain_margin = 1 / |D|``: at that gain
    ``1 + k D = 0`` and a closed-loop pole leaves through infinity; python-control looks at finite
    frequencies only). Raises ``ValueError`` for a MIMO loop.
    """
    A, B, C, D = _as_linear(L, "stability_margins")
    _check_siso(A, B, C, "stability_margins")
    omega = _grid(L, omega)
    return _margins_jit(A, B, C, D, _state_scale(L), omega)


@eqx.filter_jit
def _margins_jit(A, B, C, D, sx, omega):
    return _batched(lambda a, b, c, d, w: _margins_core(a, b, c, d, sx, w), 2)(A, B, C, D, omega)


def _one_after_another(fn, L, channels):
    """``fn(loop_at_a_time(L, i))`` for each channel, one after the other (``lax.map`` over the
    stacked channel models), fields stacked on a last axis. Independent margin searches in one
    compiled program are otherwise scheduled concurrently, which deadlocked XLA's CPU runtime
    on the vehicle's loops (jaxlib of this project's environment)."""
    loops = [loop_at_a_time(L, i) for i in channels]
    first = loops[0]
    mats = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *[(x.A, x.B, x.C, x.D) for x in loops])

    def one(m):
        A, B, C, D = m
        return fn(eqx.tree_at(lambda x: (x.A, x.B, x.C, x.D), first, (A, B, C, D)))

    out = jax.lax.map(one, mats)
    return jax.tree_util.tree_map(lambda a: jnp.moveaxis(a, 0, -1), out)


def loop_margins(L, omega=None, *, channels=None) -> Margins:
    """Loop-at-a-time :func:`stability_margins` of a square MIMO loop: each field has a last axis
    over the channels (channel ``i`` broken, the others closed; ``channels``: which, default
    all)."""
    _A, B, _C, _D = _as_linear(L, "loop_margins")
    omega = _grid(L, omega)
    channels = tuple(range(B.shape[-1])) if channels is None else tuple(channels)
    return _one_after_another(lambda Li: stability_margins(Li, omega), L, channels)


def disk_gain_phase(alpha, skew=0.0):
    """Disk-based gain margin (dB) and phase margin (deg) of a disk margin ``alpha`` with skew
    ``skew`` (python-control's ``disk_margins`` formulas)."""
    alpha = jnp.asarray(alpha, dtype=float)
    skew = jnp.asarray(skew, dtype=float)
    g_min = (1.0 - 0.5 * alpha * (1.0 - skew)) / (1.0 + 0.5 * alpha * (1.0 + skew))
    den = 1.0 - 0.5 * alpha * (1.0 + skew)
    g_max = (1.0 + 0.5 * alpha * (1.0 - skew)) / jnp.where(den == 0, 1.0, den)
    g_max = jnp.where(den == 0, jnp.inf, g_max)
    ratio = jnp.minimum(1.0 / g_min, g_max)
    dgm = jnp.where(ratio > 0, 20.0 * jnp.log10(jnp.where(ratio > 0, ratio, 1.0)), jnp.inf)
    c = (1.0 + g_min * g_max) / jnp.where(jnp.isinf(g_max), 1.0, g_min + g_max)
    ok = jnp.abs(c) < 1.0
    dpm = jnp.where(
        jnp.isinf(g_max),
        90.0,
        jnp.where(ok, jnp.degrees(jnp.arccos(jnp.where(ok, c, 0.0))), jnp.inf),
    )
    return dgm, dpm


def _disk_alpha_fn(L, skew):
    def alpha(w):
        lw = L(w)
        return 1.0 / jnp.abs(1.0 / (1.0 + lw) + 0.5 * (skew - 1.0))

    return alpha


def _disk_core(A, B, C, D, sx, omega, skew, refine):
    alpha = _disk_alpha_fn(_siso_fn(A, B, C, D, sx), skew)
    sg = jax.lax.stop_gradient
    alpha_s = _disk_alpha_fn(_siso_fn(sg(A), sg(B), sg(C), sg(D), sx), sg(skew))
    a = jax.vmap(alpha_s)(omega)
    j = jnp.argmin(a)
    w = omega[j]
    if refine:
        lo = omega[jnp.maximum(j - 1, 0)]
        hi = omega[jnp.minimum(j + 1, omega.shape[0] - 1)]
        wr = _golden(alpha_s, lo, hi)
        w = jnp.where(alpha_s(wr) < a[j], wr, w)
    dm = alpha(sg(w))  # the minimiser is stopped: envelope theorem, exact gradient
    dgm, dpm = disk_gain_phase(dm, skew)
    return DiskMargins(disk_margin=dm, gain_margin_db=dgm, phase_margin=dpm, omega=w)


def disk_margins(L, omega=None, *, skew=0.0, refine: bool = True) -> DiskMargins:
    """Disk margin of a SISO loop ``L`` (negative-feedback convention), python-control's
    ``disk_margins(L, omega, skew)``: ``alpha = min_w 1 / |S(jw) + (skew - 1)/2|``.

    Arguments:
        L: a 1 x 1 :class:`hsvjax.Linearization`, leading batch axes allowed.
        omega: the frequency grid (rad/s); default as :func:`stability_margins`.
        skew: 0 balanced (``(S - T)/2``), 1 ``S``, -1 ``T`` (an array: differentiable).
        refine: refine the worst frequency between grid points (golden section on the exact
            response); ``False`` returns the grid minimum (python-control's value).

    Returns :class:`DiskMargins`. Raises ``ValueError`` for a MIMO loop (use
    :func:`loop_disk_margins`).
    """
    A, B, C, D = _as_linear(L, "disk_margins")
    _check_siso(A, B, C, "disk_margins")
    omega = _grid(L, omega)
    return _disk_jit(
        A, B, C, D, _state_scale(L), omega, jnp.asarray(skew, dtype=float), bool(refine)
    )


@eqx.filter_jit
def _disk_jit(A, B, C, D, sx, omega, skew, refine):
    return _batched(lambda a, b, c, d, w: _disk_core(a, b, c, d, sx, w, skew, refine), 2)(
        A, B, C, D, omega
    )


def loop_disk_margins(
    L, omega=None, *, skew=0.0, refine: bool = True, channels=None
) -> DiskMargins:
    """Loop-at-a-time :func:`disk_margins` of a square MIMO loop (last axis: the channels)."""
    _A, B, _C, _D = _as_linear(L, "loop_disk_margins")
    omega = _grid(L, omega)
    channels = tuple(range(B.shape[-1])) if channels is None else tuple(channels)
    return _one_after_another(
        lambda Li: disk_margins(Li, omega, skew=skew, refine=refine), L, channels
    )


def smooth_min(x, temperature, axis=-1):
    """``-t log sum exp(-x / t)``: a smooth lower bound of ``min(x)`` within ``t log n``."""
    t = jnp.asarray(temperature, dtype=float)
    return -t * jax.scipy.special.logsumexp(-jnp.asarray(x) / t, axis=axis)


def smooth_disk_margin(L, omega, *, skew=0.0, temperature=0.01):
    """Smooth lower bound of the disk margin of a SISO loop: :func:`smooth_min` over the grid of
    ``alpha(w)`` with ``temperature`` (in units of alpha; the bound is within
    ``temperature * log(len(omega))`` of the grid minimum). Leading batch axes allowed."""
    A, B, C, D = _as_linear(L, "smooth_disk_margin")
    _check_siso(A, B, C, "smooth_disk_margin")
    omega = _grid(L, omega)
    sx = _state_scale(L)
    skew = jnp.asarray(skew, dtype=float)

    def core(a, b, c, d, w):
        alpha = _disk_alpha_fn(_siso_fn(a, b, c, d, sx), skew)
        return smooth_min(jax.vmap(alpha)(w), temperature)

    return _batched(core, 2)(A, B, C, D, omega)


# --------------------------------------------------------------------------- modes
