"""Gain-scheduled controllers: gains designed at a set of design points of the flight envelope and
interpolated smoothly (and differentiably) in between.

A schedule is a set of design points in normalised scheduling coordinates ``s = (s - centre) /
scale`` of (Mach, dynamic pressure) or (Mach, altitude) (:class:`MachQbar`, :class:`MachAltitude`)
and an interpolation rule (:class:`NormalizedRBF`, :class:`Bilinear`) that turns the current
coordinates into convex weights over the design points. The scheduled gain is the weighted sum of
the design-point gains, so it is linear in every design-point gain and smooth in the flight
condition: the gradient of a closed-loop cost reaches the gains of every design point the vehicle
flies near.

* :class:`ScheduledLQI` -- the LQI of :mod:`hsvjax.controllers.lqr` designed on the exact
  linearization at each design point, with its own Riccati weights per point (so weights, not
  gains, are what a tuner moves: every point stays a stabilising LQR design);
* :class:`ScheduledHierarchical` -- a hierarchical law (thesis §3.2/§3.3) with its own K1..K4 per
  design point.

The operating point about which the LQI's deviations are taken is the run's own initial trim (the
controller state keeps it, as :class:`hsvjax.controllers.OpenLoop` keeps the trim inputs); the
error integrators take up the change of trim as the vehicle moves through the envelope, as they do
for the fixed-point LQI. On a one-point schedule both controllers are exactly the fixed ones.

That is fragile over a wide envelope: across the Parker et al. 2007 climb the speed grows by
2400 ft/s, so ``K(s) (x - x_0)`` grows to hundreds of times the command range and the integrators
carry the opposite; as ``K(s)`` changes along the schedule the two no longer cancel (the hidden
coupling term of gain scheduling), and a tuned schedule with larger gains departs. With
``operating_point="reference"`` the tracked states that are also fed back (V, and h where it is)
are taken as deviations from the reference instead (``V - V_r``), which removes the term; the
linear envelope objective models the reference's extra path through ``K`` (
:class:`hsvjax.tuning.LinearEnvelopeCost`).
"""

from __future__ import annotations

import abc
import json
import os
import tempfile

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import atmosphere
from .._dynamics import STATE_FIELDS, Inputs, State
from .._trim import FlightCondition, trim
from .anti_windup import BackCalculation
from .base import Controller
from .hierarchical import Hierarchical, HierarchicalGains
from .lqr import BRYSON_INPUT, BRYSON_STATE, LQI, _magnitude, lqi_gains

__all__ = [
    "AbstractScheduling",
    "MachQbar",
    "MachAltitude",
    "AbstractInterpolation",
    "NormalizedRBF",
    "Bilinear",
    "ScheduledLQI",
    "ScheduledHierarchical",
]


# ------------------------------------------------------------------------------ coordinates
class AbstractScheduling(eqx.Module):
    """Scheduling coordinates: ``raw(h, V) -> (2,)`` physical coordinates and their normalisation
    ``(raw - centre) / scale``."""

    centre: eqx.AbstractVar[jax.Array]
    scale: eqx.AbstractVar[jax.Array]

    @abc.abstractmethod
    def raw(self, h, V):
        """Physical scheduling coordinates at altitude ``h`` (ft) and speed ``V`` (ft/s)."""

    def __call__(self, h, V):
        return (self.raw(h, V) - self.centre) / self.scale


class MachQbar(AbstractScheduling):
    """(Mach, qbar in psf) of the 1976 standard atmosphere (:mod:`hsvjax.atmosphere`)."""

    centre: jax.Array = eqx.field(
        converter=lambda x: jnp.asarray(x, dtype=float), default=(9.0, 1500.0)
    )
    scale: jax.Array = eqx.field(
        converter=lambda x: jnp.asarray(x, dtype=float), default=(1.0, 500.0)
    )

    def raw(self, h, V):
        return jnp.stack([atmosphere.mach(h, V), atmosphere.dynamic_pressure(h, V)], axis=-1)


class MachAltitude(AbstractScheduling):
    """(Mach, altitude in ft) of the 1976 standard atmosphere."""

    centre: jax.Array = eqx.field(
        converter=lambda x: jnp.asarray(x, dtype=float), default=(9.0, 100_000.0)
    )
    scale: jax.Array = eqx.field(
        converter=lambda x: jnp.asarray(x, dtype=float), default=(1.0, 15_000.0)
    )

    def raw(self, h, V):
        return jnp.stack([atmosphere.mach(h, V), jnp.asarray(h, dtype=float)], axis=-1)


# ---------------------------------------------------------------------------- interpolation
class AbstractInterpolation(eqx.Module):
    """Convex interpolation weights ``weights(points (P, d), s (d,)) -> (P,)`` (non-negative, sum 1)."""

    @abc.abstractmethod
    def weights(self, points, s):
        """Weights of the design points at normalised coordinates ``s``."""


class NormalizedRBF(AbstractInterpolation):
    """Normalised Gaussian radial basis (Shepard-type partition of unity):
    ``w_i = exp(-|s - s_i|^2 / (2 width^2)) / sum_j (...)``, ``width`` in normalised units. Smooth
    (C-infinity) in ``s``; away from the design points it blends neighbours, beyond the outermost
    points it tends to the nearest one. It smooths rather than interpolates: at a design point the
    neighbours keep a share of about ``exp(-d^2 / (2 width^2))`` (``d`` the spacing), so choose
    ``width`` about half the spacing for near-interpolation. Works for scattered design points."""

    width: float = 0.5

    def __check_init__(self):
        if not self.width > 0:
            raise ValueError(f"NormalizedRBF: width must be positive, got {self.width}.")

    def weights(self, points, s):
        d2 = jnp.sum((points - s) ** 2, axis=-1)
        return jax.nn.softmax(-0.5 * d2 / self.width**2)


class Bilinear(AbstractInterpolation):
    """Bilinear (tensor-product linear) interpolation on a rectangular grid of design points, ordered
    with the second coordinate fastest (``points[i * n2 + j] = (g1[i], g2[j])``); coordinates beyond
    the grid are clamped to its edge. Exact at the design points; continuous, with kinks across grid
    lines (gradients with respect to the gains are exact everywhere, those with respect to the flight
    condition jump across grid lines)."""

    grid1: jax.Array = eqx.field(converter=lambda x: jnp.asarray(x, dtype=float))
    grid2: jax.Array = eqx.field(converter=lambda x: jnp.asarray(x, dtype=float))

    def __check_init__(self):
        for g in (self.grid1, self.grid2):
            if g.ndim != 1 or g.shape[0] < 1 or np.any(np.diff(np.asarray(g)) <= 0):
                raise ValueError(
                    "Bilinear: each grid must be a non-empty strictly increasing 1-D array."
                )

    @staticmethod
    def _hat(g, x):
        """Piecewise-linear hat weights of ``x`` on the increasing grid ``g`` (clamped)."""
        if g.shape[0] == 1:
            return jnp.ones(1)
        x = jnp.clip(x, g[0], g[-1])
        i = jnp.clip(jnp.searchsorted(g, x, side="right") - 1, 0, g.shape[0] - 2)
        t = (x - g[i]) / (g[i + 1] - g[i])
        return jnp.zeros(g.shape[0]).at[i].add(1.0 - t).at[i + 1].add(t)

    def weights(self, points, s):
        n = self.grid1.shape[0] * self.grid2.shape[0]
        if points.shape[0] != n:
            raise ValueError(
                f"Bilinear: {points.shape[0]} design points, the grid has {n}; "
                "pass a rectangular grid (second coordinate fastest)."
            )
        return jnp.outer(self._hat(self.grid1, s[0]), self._hat(self.grid2, s[1])).reshape(-1)


# ------------------------------------------------------------------------------ design points
def _trim_points(veh, conditions):
    return [trim(veh, c) for c in conditions]


def _coords(scheduling, tps):
    return jnp.stack([scheduling(tp.x.h, tp.x.V) for tp in tps])


# ---------------------------------------------------------------------------------- scheduled LQI
class ScheduledLQI(Controller):
    """LQI gains designed at each design point and interpolated over the envelope.

    ``u = u_0 - K(s) (x - x_0) - K_i(s) z``, ``dz/dt = y - r``, with ``K(s) = sum_i w_i(s) K_i``
    the interpolated gains at the measured flight condition ``s`` (:class:`AbstractScheduling` of
    the measured h, V), ``x_0``, ``u_0`` the run's initial trim (controller state) and ``z`` the
    tracking-error integrals. With ``operating_point="reference"`` the entries of ``x_0`` of the
    tracked states that are fed back (V; h if tracked) are the reference's instead (module notes):
    ``u = u_0 - K(s) (x - x_0 - E (r - y_0)) - K_i(s) z`` with ``E`` :meth:`reference_selection`. The per-point design model (reduced linearization ``A``, ``B``, ``C``
    at each design point, states as :class:`LQI`) is kept, so :meth:`with_weights` redesigns every
    point with new Riccati weights (differentiably, through :func:`hsvjax.lqr`).

    Build with :meth:`design`. Arrays (leading axis = design point): ``K`` (P, m, n), ``K_i``
    (P, m, p), ``A`` (P, n, n), ``B`` (P, n, m), ``C`` (P, p, n), ``points`` (P, 2) normalised
    coordinates; ``base`` is the :class:`LQI` of the first point (structure and names).
    """

    K: jax.Array
    K_i: jax.Array
    A: jax.Array
    B: jax.Array
    C: jax.Array
    points: jax.Array
    base: LQI
    scheduling: AbstractScheduling
    interpolation: AbstractInterpolation
    operating_point: str = eqx.field(static=True, default="initial")
    anti_windup: BackCalculation | None = None

    def __check_init__(self):
        if self.anti_windup is not None and not isinstance(self.anti_windup, BackCalculation):
            raise TypeError(
                "ScheduledLQI: anti_windup must be hsvjax.controllers.BackCalculation(...) or None, "
                f"got {self.anti_windup!r}."
            )
        if self.operating_point not in ("initial", "reference"):
            raise ValueError(
                f"ScheduledLQI: operating_point must be 'initial' or 'reference', got "
                f"{self.operating_point!r}."
            )
        P = self.points.shape[0]
        for name in ("K", "K_i", "A", "B", "C"):
            if jnp.shape(getattr(self, name))[0] != P:
                raise ValueError(
                    f"ScheduledLQI: {name} has {jnp.shape(getattr(self, name))[0]} design points, "
                    f"points has {P}."
                )

    @classmethod
    def design(
        cls,
        veh,
        conditions,
        *,
        scheduling: AbstractScheduling | None = None,
        interpolation: AbstractInterpolation | None = None,
        Q=None,
        R=None,
        Qi=None,
        tracked=("V", "gamma"),
        inputs=("Phi_c", "delta_e_c"),
        operating_point: str = "initial",
        anti_windup: BackCalculation | None = None,
    ):
        """Trim and linearize the design vehicle ``veh`` at each :class:`hsvjax.FlightCondition` of
        ``conditions`` and design an LQI at each (Bryson weights by default; ``Q``, ``R``, ``Qi``
        as in :meth:`LQI.design`, one set for all points, or with a leading design-point axis).
        ``scheduling`` default :class:`MachQbar`; ``interpolation`` default :class:`NormalizedRBF`.
        ``operating_point``: ``"initial"`` (deviations from the run's initial trim; on one point
        exactly the fixed :class:`LQI`) or ``"reference"`` (the tracked states' deviations from the
        reference; recommended for flight across the envelope, module notes). ``anti_windup``: a
        :class:`~hsvjax.controllers.BackCalculation` for the error integrators (default None:
        none; :meth:`with_anti_windup` adds one later)."""
        conditions = list(conditions)
        if not conditions or not all(isinstance(c, FlightCondition) for c in conditions):
            raise ValueError(
                "ScheduledLQI.design: give a non-empty list of hsvjax.FlightCondition design points."
            )
        scheduling = MachQbar() if scheduling is None else scheduling
        interpolation = NormalizedRBF() if interpolation is None else interpolation
        tps = _trim_points(veh, conditions)
        ctrls, designs = [], []
        for i, tp in enumerate(tps):
            pick = lambda W: (
                None
                if W is None
                else (W[i] if jnp.ndim(W) == 2 and jnp.shape(W)[0] == len(tps) else W)
            )
            c, d = LQI.design(
                veh,
                tp,
                Q=pick(Q),
                R=pick(R),
                Qi=pick(Qi),
                tracked=tracked,
                inputs=inputs,
                return_design=True,
            )
            ctrls.append(c)
            designs.append(d)
        stack = lambda xs: jnp.stack(xs)
        return cls(
            K=stack([c.K for c in ctrls]),
            K_i=stack([c.K_i for c in ctrls]),
            A=stack([d.A for d in designs]),
            B=stack([d.B for d in designs]),
            C=stack([d.C for d in designs]),
            points=_coords(scheduling, tps),
            base=ctrls[0],
            scheduling=scheduling,
            interpolation=interpolation,
            operating_point=operating_point,
            anti_windup=anti_windup,
        )

    def with_anti_windup(self, gain, lower, upper) -> ScheduledLQI:
        """The same schedule with :class:`~hsvjax.controllers.BackCalculation` anti-windup:
        ``gain`` (1/s) and the command limits ``lower``, ``upper`` in the order of the controller's
        inputs (e.g. ``(0.1, -rad(20))`` and ``(1.1, rad(20))`` for ``(Phi_c, delta_e_c)``)."""
        aw = BackCalculation(gain=gain, lower=lower, upper=upper)
        if aw.lower.shape[0] != len(self.base.input_names):
            raise ValueError(
                f"with_anti_windup: give one limit per command {self.base.input_names}; got "
                f"{aw.lower.shape[0]}."
            )
        if not self.base.integral:
            raise ValueError("with_anti_windup: this schedule has no error integrators.")
        return eqx.tree_at(lambda c: c.anti_windup, self, aw, is_leaf=lambda x: x is None)

    def reference_selection(self) -> np.ndarray:
        """``E`` (n, p): which feedback state follows which tracked output's reference (all zero
        for ``operating_point="initial"``)."""
        base = self.base
        E = np.zeros((len(base.state_names), len(base.tracked)))
        if self.operating_point == "reference":
            for j, t in enumerate(base.tracked):
                if t in base.state_names:
                    E[base.state_names.index(t), j] = 1.0
        return E

    # --------------------------------------------------------------------------- weights
    @property
    def n_points(self) -> int:
        return int(self.points.shape[0])

    def _scales(self):
        sx = jnp.array([_magnitude(s, BRYSON_STATE) for s in self.base.state_names])
        su = jnp.array([_magnitude(s, BRYSON_INPUT) for s in self.base.input_names])
        return sx, su

    def with_weights(self, Q, R, Qi) -> ScheduledLQI:
        """Redesign every point with diagonal weights ``Q`` (P, n), ``R`` (P, m), ``Qi`` (P, p) (each
        positive; units as in :meth:`LQI.design`). Differentiable in the weights."""
        sx, su = self._scales()

        def one(A, B, C, q, r, qi):
            K, K_i, _ = lqi_gains(
                A, B, C, jnp.diag(q), jnp.diag(r), jnp.diag(qi), x_scale=sx, u_scale=su
            )
            return K, K_i

        K, K_i = jax.lax.map(lambda a: one(*a), (self.A, self.B, self.C, Q, R, Qi))
        return eqx.tree_at(lambda c: (c.K, c.K_i), self, (K, K_i))

    def gains_at(self, h, V):
        """Interpolated ``(K, K_i)`` at altitude ``h`` and speed ``V``."""
        w = self.interpolation.weights(self.points, self.scheduling(h, V))
        return jnp.tensordot(w, self.K, axes=1), jnp.tensordot(w, self.K_i, axes=1)

    # ------------------------------------------------------------------------- save / load
    def to_dict(self) -> dict:
        """A JSON-ready description of the whole schedule (gains, design models, scheduling,
        interpolation, anti-windup); :meth:`from_dict` rebuilds it exactly."""
        arr = lambda a: np.asarray(a, dtype=float).tolist()
        b = self.base
        interp = self.interpolation
        if isinstance(interp, NormalizedRBF):
            interp_d = dict(kind="NormalizedRBF", width=float(interp.width))
        elif isinstance(interp, Bilinear):
            interp_d = dict(kind="Bilinear", grid1=arr(interp.grid1), grid2=arr(interp.grid2))
        else:
            raise TypeError(f"to_dict: cannot save interpolation {type(interp).__name__}.")
        if type(self.scheduling) not in (MachQbar, MachAltitude):
            raise TypeError(f"to_dict: cannot save scheduling {type(self.scheduling).__name__}.")
        aw = self.anti_windup
        from .. import __version__

        return dict(
            format="hsvjax.ScheduledLQI",
            format_version=1,
            hsvjax_version=__version__,
            operating_point=self.operating_point,
            scheduling=dict(
                kind=type(self.scheduling).__name__,
                centre=arr(self.scheduling.centre),
                scale=arr(self.scheduling.scale),
            ),
            interpolation=interp_d,
            points=arr(self.points),
            K=arr(self.K),
            K_i=arr(self.K_i),
            A=arr(self.A),
            B=arr(self.B),
            C=arr(self.C),
            base=dict(
                K=arr(b.K),
                K_i=arr(b.K_i),
                x_trim=arr(b.x_trim),
                u_trim=arr(b.u_trim),
                u_hold=arr(b.u_hold),
                state_names=list(b.state_names),
                input_names=list(b.input_names),
                tracked=list(b.tracked),
                integral=bool(b.integral),
            ),
            anti_windup=None
            if aw is None
            else dict(
                gain=float(aw.gain),
                lower=arr(aw.lower),
                upper=arr(aw.upper),
                sharpness=float(aw.sharpness),
            ),
        )

    @classmethod
    def from_dict(cls, d: dict) -> ScheduledLQI:
        """The schedule described by ``d`` (from :meth:`to_dict`)."""
        if not isinstance(d, dict) or d.get("format") != "hsvjax.ScheduledLQI":
            raise ValueError(
                "ScheduledLQI.from_dict: not a saved ScheduledLQI (no 'format': "
                "'hsvjax.ScheduledLQI'); save one with ScheduledLQI.save."
            )
        if d.get("format_version") != 1:
            raise ValueError(
                f"ScheduledLQI.from_dict: format_version {d.get('format_version')!r} is not known "
                "to this hsvjax (1 is); upgrade hsvjax."
            )
        a = lambda x: jnp.asarray(x, dtype=float)
        sd = d["scheduling"]
        kinds = {"MachQbar": MachQbar, "MachAltitude": MachAltitude}
        if sd["kind"] not in kinds:
            raise ValueError(f"ScheduledLQI.from_dict: unknown scheduling {sd['kind']!r}.")
        scheduling = kinds[sd["kind"]](centre=sd["centre"], scale=sd["scale"])
        idd = d["interpolation"]
        if idd["kind"] == "NormalizedRBF":
            interpolation = NormalizedRBF(width=float(idd["width"]))
        elif idd["kind"] == "Bilinear":
            interpolation = Bilinear(grid1=idd["grid1"], grid2=idd["grid2"])
        else:
            raise ValueError(f"ScheduledLQI.from_dict: unknown interpolation {idd['kind']!r}.")
        bd = d["base"]
        base = LQI(
            K=a(bd["K"]),
            K_i=a(bd["K_i"]),
            x_trim=a(bd["x_trim"]),
            u_trim=a(bd["u_trim"]),
            u_hold=a(bd["u_hold"]),
            state_names=tuple(bd["state_names"]),
            input_names=tuple(bd["input_names"]),
            tracked=tuple(bd["tracked"]),
            integral=bool(bd["integral"]),
        )
        awd = d.get("anti_windup")
        aw = (
            None
            if awd is None
            else BackCalculation(
                gain=awd["gain"],
                lower=awd["lower"],
                upper=awd["upper"],
                sharpness=float(awd["sharpness"]),
            )
        )
        return cls(
            K=a(d["K"]),
            K_i=a(d["K_i"]),
            A=a(d["A"]),
            B=a(d["B"]),
            C=a(d["C"]),
            points=a(d["points"]),
            base=base,
            scheduling=scheduling,
            interpolation=interpolation,
            operating_point=d["operating_point"],
            anti_windup=aw,
        )

    def save(self, path) -> str:
        """Write the schedule to the JSON file ``path`` (:meth:`to_dict`); returns the path."""
        path = os.fspath(path)
        fd, tmp = tempfile.mkstemp(dir=os.path.dirname(os.path.abspath(path)), suffix=".tmp")
        try:
            with os.fdopen(fd, "w") as f:
                json.dump(self.to_dict(), f)
            os.replace(tmp, path)
        except BaseException:
            os.unlink(tmp)
            raise
        return path

    @classmethod
    def load(cls, path) -> ScheduledLQI:
        """The schedule saved by :meth:`save` in ``path``."""
        try:
            with open(path) as f:
                d = json.load(f)
        except (OSError, json.JSONDecodeError) as err:
            raise ValueError(f"ScheduledLQI.load: cannot read {os.fspath(path)!r}: {err}") from None
        return cls.from_dict(d)

    # ------------------------------------------------------------------------- interface
    @property
    def measures(self):
        names = set(self.base.measures) | {"h", "V"}
        return tuple(f for f in STATE_FIELDS if f in names)

    def init(self, tp, ref0):
        x0 = tp.state(phi_actuator=True, surface_actuators=True)
        return dict(
            z=self.base.init(tp, ref0),
            x0=self.base._feedback_state(x0),
            u0=jnp.stack([tp.u.Phi, tp.u.delta_e]),
        )

    def state_scale(self, xc):
        return dict(
            z=self.base.state_scale(xc["z"]), x0=jnp.ones_like(xc["x0"]), u0=jnp.ones_like(xc["u0"])
        )

    def step(self, t, y: State, xc, r):
        K, K_i = self.gains_at(y.h, y.V)
        base = self.base
        idx = {"Phi": 0, "delta_e": 1}
        u_op = jnp.stack(
            [xc["u0"][idx[n[:-2] if n.endswith("_c") else n]] for n in base.input_names]
        )
        dx = base._feedback_state(y) - xc["x0"]
        E = self.reference_selection()
        if E.any():
            # tracked states fed back: deviation from the reference, not from the initial trim
            yt, rt = base._tracked_outputs(y, r)
            dx = jnp.where(E.any(axis=1), jnp.asarray(E) @ (yt - rt), dx)
        u = u_op - K @ dx
        if base.integral:
            u = u - K_i @ xc["z"]
            yt, rt = base._tracked_outputs(y, r)
            z_dot = yt - rt
            if self.anti_windup is not None:
                z_dot = z_dot + self.anti_windup.correction(K_i, u)
        else:
            z_dot = jnp.zeros(0)
        vals = dict(Phi=xc["u0"][0], delta_e=xc["u0"][1], delta_c=None)
        for i, name in enumerate(base.input_names):
            vals[name[:-2] if name.endswith("_c") else name] = u[i]
        zero = jax.tree_util.tree_map(jnp.zeros_like, xc)
        return Inputs(**vals), dict(zero, z=z_dot)


# --------------------------------------------------------------------------- scheduled hierarchical
class ScheduledHierarchical(Controller):
    """A hierarchical law (:class:`hsvjax.controllers.Hierarchical`, new or original) whose K1..K4
    are scheduled: ``gains`` holds (P, 4) gains, one row per design point (``points`` (P, 2)
    normalised coordinates); the law flies with the interpolated gains at the measured h, V. On a
    one-point schedule it is ``base`` with that point's gains."""

    gains: jax.Array
    points: jax.Array
    base: Hierarchical
    scheduling: AbstractScheduling
    interpolation: AbstractInterpolation

    def __check_init__(self):
        if jnp.shape(self.gains)[-1] != 4 or jnp.shape(self.gains)[0] != self.points.shape[0]:
            raise ValueError(
                f"ScheduledHierarchical: gains must be (P, 4) with P = {self.points.shape[0]} "
                f"design points, got {jnp.shape(self.gains)}."
            )

    @classmethod
    def from_points(
        cls,
        base: Hierarchical,
        veh,
        conditions,
        gains=None,
        *,
        scheduling: AbstractScheduling | None = None,
        interpolation: AbstractInterpolation | None = None,
    ):
        """Design points at the trims of ``conditions`` on ``veh``; ``gains`` (P, 4) default the base
        law's gains at every point."""
        scheduling = MachQbar() if scheduling is None else scheduling
        interpolation = NormalizedRBF() if interpolation is None else interpolation
        tps = _trim_points(veh, list(conditions))
        g = base.gains
        row = jnp.stack(
            [jnp.asarray(g.K1), jnp.asarray(g.K2), jnp.asarray(g.K3), jnp.asarray(g.K4)]
        )
        gains = jnp.tile(row, (len(tps), 1)) if gains is None else jnp.asarray(gains, dtype=float)
        return cls(
            gains=gains,
            points=_coords(scheduling, tps),
            base=base,
            scheduling=scheduling,
            interpolation=interpolation,
        )

    def gains_at(self, h, V) -> HierarchicalGains:
        w = self.interpolation.weights(self.points, self.scheduling(h, V))
        k = jnp.tensordot(w, self.gains, axes=1)
        return HierarchicalGains(K1=k[0], K2=k[1], K3=k[2], K4=k[3])

    def _at(self, h, V):
        return eqx.tree_at(lambda c: c.gains, self.base, self.gains_at(h, V))

    @property
    def measures(self):
        return self.base.measures

    def init(self, tp, ref0):
        return self.base.init(tp, ref0)

    def state_scale(self, xc):
        return self.base.state_scale(xc)

    def step(self, t, y: State, xc, r):
        return self._at(y.h, y.V).step(t, y, xc, r)
