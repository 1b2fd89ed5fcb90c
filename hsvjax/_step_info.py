"""Step-response metrics with python-control's names and defaults, and smooth surrogates.

:func:`step_info` follows python-control's ``step_info`` for time-response data (``RiseTime``,
``SettlingTime``, ``SettlingMin``, ``SettlingMax``, ``Overshoot``, ``Undershoot``, ``Peak``,
``PeakTime``, ``SteadyStateValue``; ``SettlingTimeThreshold=0.02``, ``RiseTimeLimits=(0.1, 0.9)``,
the final sample as the steady-state value unless ``yfinal`` is given). For a
:class:`hsvjax.Simulation` the response is the named output minus its initial (trim) value.

:func:`smooth_step_info` gives differentiable surrogates for tuning (rise time from the time
spent below each level, settling time as the integral of a "still leaves the band later" indicator, overshoot
and peak from soft maxima); they approach the exact metrics as the widths shrink (the settling
surrogate approaches the time the response enters the band for good).

Units: seconds; percent for overshoot and undershoot; the output's units otherwise.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

__all__ = ["SmoothStepInfo", "StepInfo", "smooth_step_info", "step_info", "step_output"]

_OUTPUTS = ("gamma", "V", "h", "alpha", "theta", "Q", "Mach", "Phi", "delta_e", "eta<i>")


class StepInfo(eqx.Module):
    """python-control's ``step_info`` dictionary as a Module (same names); :meth:`as_dict` gives
    the dictionary. Leading axes for a batch of responses."""

    RiseTime: jax.Array
    SettlingTime: jax.Array
    SettlingMin: jax.Array
    SettlingMax: jax.Array
    Overshoot: jax.Array
    Undershoot: jax.Array
    Peak: jax.Array
    PeakTime: jax.Array
    SteadyStateValue: jax.Array

    def as_dict(self) -> dict:
        return {
            k: getattr(self, k)
            for k in (
                "RiseTime",
                "SettlingTime",
                "SettlingMin",
                "SettlingMax",
                "Overshoot",
                "Undershoot",
                "Peak",
                "PeakTime",
                "SteadyStateValue",
            )
        }


class SmoothStepInfo(eqx.Module):
    """Smooth surrogates (see :func:`smooth_step_info`): ``rise_time`` (s), ``settling_time``
    (s), ``overshoot`` (%), ``undershoot`` (%), ``peak`` (output units)."""

    rise_time: jax.Array
    settling_time: jax.Array
    overshoot: jax.Array
    undershoot: jax.Array
    peak: jax.Array


def step_output(sim, output: str = "gamma", *, relative: bool = True):
    """``(ts, y)`` of a :class:`hsvjax.Simulation` output (``gamma``, ``V``, ``h``, ``alpha``,
    ``theta``, ``Q``, ``Mach``, ``eta<i>``, or the actual inputs ``Phi``, ``delta_e``), minus the
    initial value when ``relative``. Samples after the end of a failed run are NaN."""
    x = sim.x
    if output == "gamma":
        y = x.theta - x.alpha
    elif output == "Mach":
        y = sim.mach
    elif output in ("V", "h", "alpha", "theta", "Q"):
        y = getattr(x, output)
    elif output in ("Phi", "delta_e"):
        y = getattr(sim.u, output)
    elif output.startswith("eta") and output[3:].isdigit():
        y = x.eta[..., int(output[3:]) - 1]
    else:
        raise ValueError(f"step_info: unknown output {output!r}; choose from {_OUTPUTS}.")
    if relative:
        y = y - y[..., :1]
    return sim.ts, y


def _inputs(data, ts, output, relative):
    if hasattr(data, "ts") and hasattr(data, "x"):
        if ts is not None:
            raise ValueError("step_info: give either a Simulation or (response, ts), not both.")
        return step_output(data, output, relative=relative)
    if ts is None:
        raise ValueError("step_info: time-response data needs the matching time vector `ts`.")
    ts, y = jnp.asarray(ts, dtype=float), jnp.asarray(data, dtype=float)
    if ts.ndim != 1 or y.shape[-1] != ts.shape[0]:
        raise ValueError(
            f"step_info: response shape {y.shape} does not end in len(ts) = {ts.shape[0]}."
        )
    return ts, y


def _steady_state(y, yfinal):
    """The steady-state value of each response: the last sample when ``yfinal`` is None, else
    ``yfinal`` as given (a NaN one stays NaN: no metric can be computed from it)."""
    if yfinal is None:
        return y[..., -1]
    return jnp.broadcast_to(jnp.asarray(yfinal, dtype=float), y.shape[:-1])


def _step_info_core(T, y, inf, thr, lo, hi):
    n = T.shape[0]
    sgn = jnp.sign(inf)
    good = jnp.isfinite(inf) & (inf != 0)
    idx = jnp.arange(n)
    above_lo = sgn * (y - lo * inf) >= 0
    above_hi = sgn * (y - hi * inf) >= 0
    i_lo, i_hi = jnp.argmax(above_lo), jnp.argmax(above_hi)
    reached = jnp.any(above_lo) & jnp.any(above_hi)
    rise = jnp.where(reached, T[i_hi] - T[i_lo], jnp.nan)
    outside = jnp.abs(y / inf - 1.0) >= thr
    last = jnp.max(jnp.where(outside, idx, -1))
    settled = last + 1
    settling = jnp.where(settled < n, T[jnp.minimum(settled, n - 1)], jnp.nan)
    after = idx >= i_hi
    smin = jnp.minimum(jnp.min(jnp.where(after, y, jnp.inf)), inf)
    smax = jnp.maximum(jnp.max(jnp.where(after, y, -jnp.inf)), inf)
    y_os = jnp.max(sgn * y)
    dy_os = jnp.abs(y_os) - jnp.abs(inf)
    overshoot = jnp.where(dy_os > 0, jnp.abs(100.0 * dy_os / inf), 0.0)
    y_us = y[jnp.argmin(sgn * y)]
    undershoot = jnp.where(sgn * y_us < 0, -100.0 * y_us / inf, 0.0)
    k = jnp.argmax(jnp.abs(y))
    nan = jnp.nan
    return StepInfo(
        RiseTime=jnp.where(good, rise, nan),
        SettlingTime=jnp.where(good, settling, nan),
        SettlingMin=jnp.where(good, smin, nan),
        SettlingMax=jnp.where(good, smax, nan),
        Overshoot=jnp.where(good, overshoot, nan),
        Undershoot=jnp.where(good, undershoot, nan),
        Peak=jnp.where(good, jnp.abs(y[k]), jnp.inf),
        PeakTime=jnp.where(good, T[k], jnp.inf),
        SteadyStateValue=jnp.where(good, inf, nan),
    )


def step_info(
    data,
    ts=None,
    *,
    output: str = "gamma",
    yfinal=None,
    SettlingTimeThreshold=0.02,
    RiseTimeLimits=(0.1, 0.9),
    relative: bool = True,
) -> StepInfo:
    """Step-response characteristics, as python-control's ``step_info`` on response data.

    Arguments:
        data: a :class:`hsvjax.Simulation` (then ``output`` names the signal, see
            :func:`step_output`) or a response array ``(..., len(ts))``.
        ts: the time vector (s) for an array response.
        output: the Simulation output (default ``gamma``, rad).
        yfinal: steady-state value (default ``None``: the last sample of the response); a
            NaN or infinite ``yfinal`` is taken as given, so every metric is NaN (``Peak`` and
            ``PeakTime`` ``inf``), as python-control.
        SettlingTimeThreshold: the settling band, relative to ``yfinal``.
        RiseTimeLimits: the rise-time levels, relative to ``yfinal``.
        relative: for a Simulation, subtract the initial (trim) value first.

    Returns a :class:`StepInfo` (NaN metrics for a zero or non-finite steady-state value; NaN
    rise time when a level is never reached). Jittable, vmappable over leading axes.
    """
    ts, y = _inputs(data, ts, output, relative)
    lo, hi = (float(v) for v in RiseTimeLimits)
    if not 0.0 <= lo < hi:
        raise ValueError(
            f"step_info: RiseTimeLimits must satisfy 0 <= low < high, got {RiseTimeLimits}."
        )
    yf = _steady_state(y, yfinal)
    f = lambda yy, yff: _step_info_core(ts, yy, yff, SettlingTimeThreshold, lo, hi)
    for _ in range(y.ndim - 1):
        f = jax.vmap(f)
    return f(y, yf)


def _trapezoid(ts, a):
    return jnp.sum(0.5 * (a[1:] + a[:-1]) * jnp.diff(ts))


def _smooth_core(T, y, inf, thr, lo, hi, width):
    r = y / inf
    w = width
    # time before the first crossing of each level = time the running maximum stays below it
    # (a smooth running maximum: cumulative log-sum-exp)
    r_run = w * jax.lax.cumlogsumexp(r / w)
    below = lambda level: _trapezoid(T, jax.nn.sigmoid((level - r_run) / w))
    rise = below(hi) - below(lo)
    dev = jnp.sqrt((r - 1.0) ** 2 + (0.1 * w) ** 2)
    out = jax.nn.sigmoid((dev - thr) / (w * thr))
    # time until the response stays in the band = integral of "still outside later" (the
    # reverse running maximum of the smooth outside indicator)
    settling = T[0] + _trapezoid(T, jax.lax.cummax(out, reverse=True))
    soft = lambda v, s: s * jax.nn.softplus(v / s)
    rmax = w * jax.scipy.special.logsumexp(r / w)
    rmin = -w * jax.scipy.special.logsumexp(-r / w)
    overshoot = 100.0 * soft(rmax - 1.0, w)
    undershoot = 100.0 * soft(-rmin, w)
    ay = jnp.sqrt(y**2 + (w * inf) ** 2 * 1e-4)
    peak = jnp.abs(inf) * w * jax.scipy.special.logsumexp(ay / jnp.abs(inf) / w)
    return SmoothStepInfo(
        rise_time=rise,
        settling_time=settling,
        overshoot=overshoot,
        undershoot=undershoot,
        peak=peak,
    )


def smooth_step_info(
    data,
    ts=None,
    *,
    output: str = "gamma",
    yfinal=None,
    SettlingTimeThreshold=0.02,
    RiseTimeLimits=(0.1, 0.9),
    width=0.01,
    relative: bool = True,
) -> SmoothStepInfo:
    """Differentiable surrogates of :func:`step_info` (same inputs), on the response normalised
    by ``yfinal`` (default ``None``: the last sample; a NaN ``yfinal`` gives NaN surrogates):

    * rise time: ``int sigmoid((0.9 - m) / width) dt - int sigmoid((0.1 - m) / width) dt`` with
      ``m`` a smooth running maximum of ``r`` (the time before the first crossing of each level);
    * settling time: ``t0 + int max_{s >= t} sigmoid((|r(s) - 1| - thr) / (width thr)) dt``, the
      time until the response stays inside the band (differentiable through the sample that
      leaves the band last);
    * overshoot, undershoot (%): softplus (width ``width``) of the soft maximum (log-sum-exp,
      ``width``) of ``r - 1`` and of ``-r``; these bound the exact values from above;
    * peak: soft maximum of ``|y|``.

    Returns a :class:`SmoothStepInfo`."""
    ts, y = _inputs(data, ts, output, relative)
    lo, hi = (float(v) for v in RiseTimeLimits)
    yf = _steady_state(y, yfinal)
    f = lambda yy, yff: _smooth_core(ts, yy, yff, SettlingTimeThreshold, lo, hi, width)
    for _ in range(y.ndim - 1):
        f = jax.vmap(f)
    return f(y, yf)
