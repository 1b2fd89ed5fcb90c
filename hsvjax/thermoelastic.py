"""Thermoelastic plant data of Wilcox et al. 2010: mode frequencies against structural temperature,
the time-varying temperature profile of their simulation, and their additive bounded disturbance.

Plain maths (pure, differentiable ``jnp`` functions) plus three small data Modules:

* :func:`mode_frequencies` -- the natural frequencies of the three free–free modes (rad/s) as a
  smooth function of the mean structural temperature, interpolating Wilcox et al. 2010 Table 1.
  The table lists five linear nose-to-tail profiles (900/500, 800/400, 700/300, 600/200,
  500/100 °F, i.e. mean temperatures 700 … 300 °F). Its header says Hz, but the values are those
  of the free–free modes of this model family in rad/s (and 24 Hz would be far too stiff for a
  100 ft titanium-framed vehicle), so they are used as rad/s. The interpolant is the monotone
  piecewise-cubic Hermite one (Fritsch–Carlson, as ``scipy.interpolate.PchipInterpolator``):
  continuously differentiable, no overshoot, and held constant (clamped) outside 300–700 °F.
* :func:`temperature_profile` -- the nose and tail temperatures of their eq. 46:
  ``T_nose = 675 - 225 cos(pi t / 10)``, ``T_tail = 450 - 350 cos(pi t / 3)`` where that is below
  ``T_nose``, else ``T_nose`` (the tail is never hotter than the nose).
* :class:`ThermalSchedule` -- a time-varying vehicle ``(t, veh) -> veh`` for the simulation engine
  (``Scenario.plant_schedule``): the modes' frequencies follow the temperature profile.
* :class:`BoundedDisturbance` -- the additive disturbance on the state derivatives of their eq. 47
  (``Scenario.disturbance``): smooth, bounded, non-vanishing sums of sinusoids on V', alpha', Q' and
  the three modal accelerations.

See docs/references.md (Wilcox et al. 2010) and docs/model.md.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp

from . import atmosphere
from ._dynamics import State
from ._vehicle import Vehicle
from .references import Reference

#: Mean structural temperatures (°F) of Wilcox et al. 2010 Table 1's five profiles, ascending.
TABLE_TEMPERATURES = (300.0, 400.0, 500.0, 600.0, 700.0)
#: Their mode frequencies (rad/s; see the module notes on the table's unit), one row per mode,
#: in the order of :data:`TABLE_TEMPERATURES` (profiles 500/100 … 900/500 °F).
TABLE_FREQUENCIES = (
    (24.7, 24.3, 23.9, 23.0, 23.0),
    (53.5, 52.6, 51.8, 50.9, 49.9),
    (106.2, 104.4, 102.7, 101.0, 98.9),
)
#: Mean temperature (°F) of the reference profile 700/300 °F at which the ``three_mode`` preset's
#: frequencies are given.
REFERENCE_TEMPERATURE = 500.0


def _pchip_slopes(xp, fp):
    """Fritsch–Carlson derivative estimates at the knots (the rule of SciPy's PchipInterpolator)."""
    h = jnp.diff(xp)
    d = jnp.diff(fp, axis=-1) / h
    dl, dr = d[..., :-1], d[..., 1:]
    hl, hr = h[:-1], h[1:]
    w1, w2 = 2.0 * hr + hl, hr + 2.0 * hl
    same = (dl * dr) > 0.0
    safe_l = jnp.where(same, dl, 1.0)
    safe_r = jnp.where(same, dr, 1.0)
    interior = jnp.where(same, (w1 + w2) / (w1 / safe_l + w2 / safe_r), 0.0)

    def end(d0, d1, h0, h1):
        s = ((2.0 * h0 + h1) * d0 - h0 * d1) / (h0 + h1)
        s = jnp.where(jnp.sign(s) != jnp.sign(d0), 0.0, s)
        return jnp.where(
            (jnp.sign(d0) != jnp.sign(d1)) & (jnp.abs(s) > jnp.abs(3.0 * d0)), 3.0 * d0, s
        )

    first = end(d[..., 0], d[..., 1], h[0], h[1])
    last = end(d[..., -1], d[..., -2], h[-1], h[-2])
    return jnp.concatenate([first[..., None], interior, last[..., None]], axis=-1)


def pchip(x, xp, fp):
    """Monotone piecewise-cubic Hermite interpolation of ``fp`` (..., n) at the increasing knots
    ``xp`` (n,), evaluated at the scalar ``x`` and clamped (held at the end values) outside
    ``[xp[0], xp[-1]]``. Differentiable in ``x`` and in the data."""
    xp = jnp.asarray(xp, dtype=float)
    fp = jnp.asarray(fp, dtype=float)
    if xp.ndim != 1 or xp.shape[0] < 3 or fp.shape[-1] != xp.shape[0]:
        raise ValueError(
            f"pchip needs >= 3 increasing knots and data with the knots on the last axis; "
            f"got knots {xp.shape} and data {fp.shape}."
        )
    m = _pchip_slopes(xp, fp)
    xc = jnp.clip(x, xp[0], xp[-1])
    i = jnp.clip(jnp.searchsorted(xp, xc, side="right") - 1, 0, xp.shape[0] - 2)
    h = xp[i + 1] - xp[i]
    s = (xc - xp[i]) / h
    h00 = (1.0 + 2.0 * s) * (1.0 - s) ** 2
    h10 = s * (1.0 - s) ** 2
    h01 = s**2 * (3.0 - 2.0 * s)
    h11 = s**2 * (s - 1.0)
    return h00 * fp[..., i] + h10 * h * m[..., i] + h01 * fp[..., i + 1] + h11 * h * m[..., i + 1]


def mode_frequencies(mean_temperature, table=None):
    """Frequencies (rad/s) of the three free–free modes at a mean structural temperature (°F).

    ``table``: ``(temperatures (n,), frequencies (3, n))``; default Wilcox et al. 2010 Table 1
    (:data:`TABLE_TEMPERATURES`, :data:`TABLE_FREQUENCIES`). Clamped outside the table.
    """
    temps, freqs = (TABLE_TEMPERATURES, TABLE_FREQUENCIES) if table is None else table
    return pchip(mean_temperature, jnp.asarray(temps), jnp.asarray(freqs))


def temperature_profile(t):
    """Nose and tail temperatures (°F) at time ``t`` (s), Wilcox et al. 2010 eq. 46."""
    t_nose = 675.0 - 225.0 * jnp.cos(math.pi * t / 10.0)
    t_tail = 450.0 - 350.0 * jnp.cos(math.pi * t / 3.0)
    return t_nose, jnp.minimum(t_tail, t_nose)


def mean_temperature(t):
    """Mean of the linear nose-to-tail profile at time ``t`` (°F)."""
    t_nose, t_tail = temperature_profile(t)
    return 0.5 * (t_nose + t_tail)


class ThermalSchedule(eqx.Module):
    """Time-varying vehicle: the flexible modes' frequencies follow the structural temperature.

    ``schedule(t, veh)`` returns ``veh`` with ``omega = veh.omega * w(T(t)) / w(T_ref)``: the table
    frequencies ``w`` at the mean temperature ``T(t)`` of :func:`temperature_profile`, relative to
    the reference profile at which the vehicle's own frequencies are given (500 °F mean, the
    700/300 °F profile of the ``three_mode`` preset). The nominal ``three_mode`` vehicle thus gets
    exactly the interpolated table values, and a perturbed vehicle keeps its perturbation. The
    damping ratios stay constant (0.02 in Wilcox et al. 2010).

    Fields (arrays): ``temperatures`` (n,) °F, ``frequencies`` (3, n) rad/s, ``reference`` °F.
    """

    temperatures: jax.Array = eqx.field(default_factory=lambda: jnp.asarray(TABLE_TEMPERATURES))
    frequencies: jax.Array = eqx.field(default_factory=lambda: jnp.asarray(TABLE_FREQUENCIES))
    reference: jax.Array = eqx.field(default_factory=lambda: jnp.asarray(REFERENCE_TEMPERATURE))

    def __check_init__(self):
        if jnp.shape(self.frequencies)[-1] != jnp.shape(self.temperatures)[-1]:
            raise ValueError(
                "ThermalSchedule: frequencies need one column per table temperature; got "
                f"{jnp.shape(self.frequencies)} for {jnp.shape(self.temperatures)}."
            )

    def mean_temperature(self, t):
        return mean_temperature(t)

    def omega_ratio(self, t):
        """``w(T(t)) / w(T_ref)`` per mode."""
        table = (self.temperatures, self.frequencies)
        return mode_frequencies(mean_temperature(t), table) / mode_frequencies(
            self.reference, table
        )

    def __call__(self, t, veh: Vehicle) -> Vehicle:
        n = jnp.shape(self.frequencies)[0]
        if veh.n_modes != n:
            raise ValueError(
                f"ThermalSchedule has {n} modes but the vehicle has {veh.n_modes}; use the "
                "three_mode preset (or pass a table with one row per mode)."
            )
        return eqx.tree_at(lambda v: v.omega, veh, veh.omega * self.omega_ratio(t))


def _two_tone(t, w, phase):
    # A bounded, non-vanishing, smooth signal of peak magnitude <= 1.
    return 0.6 * jnp.sin(w * t + phase) + 0.4 * jnp.sin(2.7 * w * t + 1.3 * phase + 0.5)


class BoundedDisturbance(eqx.Module):
    """Additive bounded disturbance on the state derivatives (Wilcox et al. 2010 eq. 47).

    ``disturbance(t, x)`` returns a :class:`hsvjax.State` with the structure of ``x`` holding
    ``f_V`` (ft/s^2) on V', ``f_alpha`` (rad/s) on alpha', ``f_Q`` (rad/s^2) on Q', ``f_eta``
    (one per mode) on the modal accelerations eta'' and zero elsewhere. Each channel is a sum of
    two sinusoids (``amplitude * (0.6 sin(w t + p) + 0.4 sin(2.7 w t + 1.3 p + 0.5))``), so its
    magnitude never exceeds its ``amplitude``. ``frequencies`` (rad/s) set the base tone of each
    channel.

    Default magnitudes: those of the paper's Fig. 7 (1e-3 ft/s^2 on V', 2 deg/s^2 on Q', 0.05, 0.01,
    1e-3 on the modal accelerations, each mode a tenth of the one before as the paper describes)
    except on alpha': 0.2 deg/s instead of the figure's 10 deg/s (:meth:`figure7` gives those). An
    alpha' disturbance can only be cancelled by direct lift, and the surfaces of this model give
    about 0.035 1/s of alpha' per rad of combined elevator and canard deflection at Mach 7.5 (the
    paper's own B0 has 0.017 per rad of elevator): 10 deg/s would need about 5 rad of surface
    deflection, so no controller can reject it, while 0.2 deg/s needs about 6 deg of each surface.

    Fields (arrays): ``amplitudes`` (6,) in the order V', alpha', Q', eta1'', eta2'', eta3'';
    ``frequencies`` (6,) rad/s; ``phases`` (6,) rad.
    """

    amplitudes: jax.Array = eqx.field(
        default_factory=lambda: jnp.array(
            [1e-3, math.radians(0.2), math.radians(2.0), 0.05, 0.01, 1e-3]
        )
    )
    frequencies: jax.Array = eqx.field(
        default_factory=lambda: jnp.array([0.5, 0.7, 0.9, 1.1, 1.3, 1.7])
    )
    phases: jax.Array = eqx.field(default_factory=lambda: jnp.array([0.0, 1.0, 2.0, 0.5, 1.5, 2.5]))

    def __check_init__(self):
        for name in ("amplitudes", "frequencies", "phases"):
            if jnp.shape(getattr(self, name))[-1:] != (6,):
                raise ValueError(
                    f"BoundedDisturbance.{name} needs 6 entries (V', alpha', Q', eta1'', "
                    f"eta2'', eta3''); got shape {jnp.shape(getattr(self, name))}."
                )

    @classmethod
    def figure7(cls) -> BoundedDisturbance:
        """The magnitudes read off Wilcox et al. 2010 Fig. 7 (10 deg/s on alpha'; see above)."""
        return cls(
            amplitudes=jnp.array([1e-3, math.radians(10.0), math.radians(2.0), 0.05, 0.01, 1e-3])
        )

    def values(self, t):
        """The six disturbance channels at ``t`` (V', alpha', Q', eta1'', eta2'', eta3'')."""
        return self.amplitudes * _two_tone(t, self.frequencies, self.phases)

    def __call__(self, t, x: State) -> State:
        f = self.values(t)
        n = jnp.shape(x.eta)[-1]
        if n != 3:
            raise ValueError(
                f"BoundedDisturbance has 3 modal channels but the plant has {n} modes."
            )
        zero = lambda v: None if v is None else jnp.zeros_like(v)
        return State(
            h=zero(x.h),
            V=f[0] + zero(x.V),
            alpha=f[1] + zero(x.alpha),
            theta=zero(x.theta),
            Q=f[2] + zero(x.Q),
            eta=zero(x.eta),
            eta_dot=f[3:] + zero(x.eta_dot),
            Phi=zero(x.Phi),
            Phi_dot=zero(x.Phi_dot),
            delta_e=zero(x.delta_e),
            delta_c=zero(x.delta_c),
        )


def _cosine_ramp(t, t1, t2):
    s = jnp.clip((t - t1) / (t2 - t1), 0.0, 1.0)
    return 0.5 * (1.0 - jnp.cos(math.pi * s))


class TrackingManeuver(eqx.Module):
    """The commands of the thermoelastic tracking scenario (after Wilcox et al. 2010 Fig. 8): a
    smooth velocity increase of ``dV`` (ft/s) between ``t_ramp`` (s) and flight-path pulses of
    ``pulse_amplitude`` (rad) with signs ``pulse_signs`` starting at ``pulse_starts`` (s), each a
    raised-cosine up, a hold and a raised-cosine down of ``pulse_rise`` seconds each, which gives the
    pitch-rate manoeuvres. ``__call__(t)`` returns a :class:`hsvjax.references.Reference`
    (V, gamma; h is the start altitude, not tracked; mach of V at h)."""

    V0: jax.Array
    h0: jax.Array
    gamma0: jax.Array
    dV: jax.Array = eqx.field(default_factory=lambda: jnp.asarray(1000.0))
    t_ramp: jax.Array = eqx.field(default_factory=lambda: jnp.array([2.0, 30.0]))
    pulse_amplitude: jax.Array = eqx.field(default_factory=lambda: jnp.asarray(math.radians(1.0)))
    pulse_starts: jax.Array = eqx.field(default_factory=lambda: jnp.array([3.0, 11.0, 19.0, 27.0]))
    pulse_signs: jax.Array = eqx.field(default_factory=lambda: jnp.array([1.0, -1.0, 1.0, -1.0]))
    pulse_rise: jax.Array = eqx.field(default_factory=lambda: jnp.asarray(1.5))

    def V(self, t):
        return self.V0 + self.dV * _cosine_ramp(t, self.t_ramp[0], self.t_ramp[1])

    def gamma(self, t):
        w = self.pulse_rise
        s = self.pulse_starts
        up = _cosine_ramp(t, s, s + w)
        down = _cosine_ramp(t, s + 2.0 * w, s + 3.0 * w)
        return self.gamma0 + self.pulse_amplitude * jnp.sum(self.pulse_signs * (up - down))

    def __call__(self, t):
        V = self.V(t)
        return Reference(
            V=V,
            gamma=self.gamma(t),
            h=jnp.asarray(self.h0, dtype=float),
            mach=atmosphere.mach(self.h0, V),
        )
