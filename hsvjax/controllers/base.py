"""The controller interface.

A controller is an ``equinox.Module``: its array fields are gains and design data (vmappable,
differentiable), its static fields the structure. The simulation engine calls

* ``init(veh_design, trim_point, ref0) -> xc``: the controller state at t = 0 (any pytree);
* ``step(t, y, xc, r) -> (commands, xc_dot)``: commands (:class:`hsvjax.Inputs`) and the
  controller-state derivative, from the measurement ``y`` (an :class:`hsvjax.State` in which only
  the fields named in ``measures`` are present; the rest are ``None``) and the reference ``r``
  (:class:`hsvjax.references.Reference`).

``step`` must be a pure function; it is traced once and integrated with the plant by diffrax.
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax
import jax.numpy as jnp

from .._dynamics import STATE_FIELDS, Inputs, State

ALL_MEASUREMENTS = STATE_FIELDS


class Controller(eqx.Module):
    """Abstract base class of all controllers (see the module docstring)."""

    @property
    @abc.abstractmethod
    def measures(self) -> tuple[str, ...]:
        """Names of the plant-state fields this controller reads."""

    @abc.abstractmethod
    def init(self, tp, ref0):
        """Controller state at the start (trim point ``tp``, first reference ``ref0``)."""

    @abc.abstractmethod
    def step(self, t, y: State, xc, r):
        """``(commands, xc_dot)`` at time ``t``."""

    def state_scale(self, xc):
        """Typical magnitude of each controller state (for solver tolerances); default 1."""
        return jax.tree_util.tree_map(jnp.ones_like, xc)


def measure(controller: Controller, x: State) -> State:
    """The measurement a controller gets: the plant state with unmeasured fields removed."""
    names = controller.measures
    bad = [n for n in names if n not in ALL_MEASUREMENTS]
    if bad:
        raise ValueError(
            f"Controller measures unknown state(s) {bad}; choose from {ALL_MEASUREMENTS}."
        )
    missing = [n for n in names if getattr(x, n) is None]
    if missing:
        raise ValueError(
            f"Controller measures {missing}, which this plant does not have "
            "(actuator states exist only when the scenario includes actuators)."
        )
    return State(**{n: (getattr(x, n) if n in names else None) for n in ALL_MEASUREMENTS})


class OpenLoop(Controller):
    """Open loop: the trim inputs plus an optional offset ``offset(t) -> (dPhi, ddelta_e)``
    (a pure function of time, e.g. a doublet built from :mod:`hsvjax.references`). The trim
    inputs are carried as a constant controller state, so the same controller works for any
    vehicle or flight condition."""

    offset: object = None

    @property
    def measures(self):
        return ()

    def init(self, tp, ref0):
        return jnp.stack([tp.u.Phi, tp.u.delta_e])

    def step(self, t, y, xc, r):
        u = xc if self.offset is None else xc + jnp.asarray(self.offset(t))
        return Inputs(Phi=u[0], delta_e=u[1]), jnp.zeros_like(xc)
