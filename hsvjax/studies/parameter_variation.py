"""The parameter-variation case study of Parker et al. 2007: the climb flown on perturbed plants
(mass, pitch inertia, mode frequencies and damping) by the controller designed on the nominal
vehicle, and a bisection for the size of perturbation at which the loop is lost."""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx

from .. import presets as _presets
from .. import scenarios as _scenarios
from .._metrics import TrackingErrors, loop_lost, tracking_errors
from .._simulate import SimResult, Simulation, simulate
from .._vehicle import Vehicle
from ..controllers.feedback_linearization import FeedbackLinearization

__all__ = [
    "VariationCase",
    "CASES",
    "ParameterVariation",
    "parameter_variation",
    "StabilityBoundary",
    "stability_boundary",
]


class VariationCase(NamedTuple):
    """A plant perturbation: multiplicative factors on mass ``m``, pitch inertia ``Iyy``, the
    flexible-mode frequencies ``omega`` and damping ratios ``zeta`` (Parker et al. 2007 varied m, I_yy and
    the vehicle length; docs/model.md maps length onto the mode frequencies)."""

    name: str
    m: float = 1.0
    Iyy: float = 1.0
    omega: float = 1.0
    zeta: float = 1.0

    def apply(self, veh: Vehicle, scale: float = 1.0) -> Vehicle:
        """``veh`` with the perturbation applied at ``scale`` (0: nominal, 1: this case; each
        factor ``f`` becomes ``1 + scale (f - 1)``)."""
        f = lambda x: 1.0 + scale * (x - 1.0)
        return eqx.tree_at(
            lambda v: (v.m, v.Iyy, v.omega, v.zeta),
            veh,
            (
                veh.m * f(self.m),
                veh.Iyy * f(self.Iyy),
                veh.omega * f(self.omega),
                veh.zeta * f(self.zeta),
            ),
        )


CASES = (
    VariationCase("case 1: m, Iyy -5%", m=0.95, Iyy=0.95),
    VariationCase("case 2: m, Iyy +5%", m=1.05, Iyy=1.05),
    VariationCase("case 3: m, Iyy -20%, omega -40%", m=0.80, Iyy=0.80, omega=0.60),
)
"""The default cases: Parker et al.'s Table 3 values are not available (the scenario notes), so ±5 % on
m and I_yy, and an extreme case 3 — a lighter vehicle (fuel burned) with softer structure — that
loses the loop through a growing first-mode (aeroelastic) oscillation. (A *heavier* vehicle with
the same softer structure keeps the loop: the inertial coupling psi^2/I_yy shrinks.)"""


class ParameterVariation(NamedTuple):
    """Result of :func:`parameter_variation`: the nominal run, one :class:`hsvjax.Simulation` per
    case (``results``, same order as ``cases``), their :class:`TrackingErrors` and whether each lost
    the loop (:func:`loop_lost`)."""

    cases: tuple
    nominal: Simulation
    results: tuple
    errors: tuple
    nominal_errors: TrackingErrors
    lost: tuple


def _parameter_variation_setup(veh, ctrl, scenario):
    veh = _presets.parker2007() if veh is None else veh
    ctrl = FeedbackLinearization.parker2007(veh, integral=True) if ctrl is None else ctrl
    if scenario is None:
        scenario = _scenarios.get("parker_climb", veh)
    return veh, ctrl, scenario


def parameter_variation(
    veh: Vehicle | None = None, cases=CASES, *, ctrl=None, scenario=None, **sim_kwargs
) -> ParameterVariation:
    """The parameter variation (Parker et al.'s parameter-variation case study): fly the climb on perturbed plants with the
    controller designed on the nominal vehicle.

    Arguments:
        veh: the nominal vehicle (default ``presets.parker2007()``).
        cases: :class:`VariationCase` s (default :data:`CASES`: m and I_yy -5 %, +5 %, and case 3
            with m, I_yy -20 % and the mode frequencies -40 %).
        ctrl: the controller (default feedback linearization ``parker2007(veh)`` with integral action, on the nominal
            vehicle).
        scenario: the scenario (default ``parker_climb``); reuse one object to share the compiled
            simulation.
        sim_kwargs: passed to :func:`hsvjax.simulate`.

    Every run starts trimmed on its own (perturbed) plant. Costs ``len(cases) + 1`` simulations
    (one compilation). Returns a :class:`ParameterVariation`. For where the loss of stability
    begins, see :func:`stability_boundary`.
    """
    veh, ctrl, scenario = _parameter_variation_setup(veh, ctrl, scenario)
    cases = tuple(cases)
    nominal = simulate(veh, ctrl, scenario, **sim_kwargs)
    results = tuple(simulate(c.apply(veh), ctrl, scenario, **sim_kwargs) for c in cases)
    return ParameterVariation(
        cases=cases,
        nominal=nominal,
        results=results,
        errors=tuple(tracking_errors(r) for r in results),
        nominal_errors=tracking_errors(nominal),
        lost=tuple(loop_lost(r) for r in results),
    )


class StabilityBoundary(NamedTuple):
    """Result of :func:`stability_boundary`: the loop holds at scale ``lo`` and is lost at ``hi``
    (the boundary lies in between); ``history`` lists ``(scale, lost, t_end, result message)`` of
    every run, in order."""

    case: VariationCase
    lo: float
    hi: float
    history: tuple

    def factors(self, scale: float) -> dict:
        """The perturbation factors at ``scale``."""
        f = lambda x: 1.0 + scale * (x - 1.0)
        c = self.case
        return dict(m=f(c.m), Iyy=f(c.Iyy), omega=f(c.omega), zeta=f(c.zeta))


def stability_boundary(
    veh: Vehicle | None = None,
    case: VariationCase = CASES[2],
    *,
    ctrl=None,
    scenario=None,
    lo: float = 0.0,
    hi: float = 1.0,
    n_iter: int = 5,
    check_ends: bool = True,
    **sim_kwargs,
) -> StabilityBoundary:
    """Bisection on the scale of ``case`` (0 = nominal, 1 = the full case) for the smallest
    perturbation that loses the loop (:func:`loop_lost`).

    Each step is one :func:`hsvjax.simulate` run of the scenario (default the climb); ``n_iter`` steps
    narrow the bracket ``[lo, hi]`` by ``2**n_iter``. With ``check_ends`` the two ends are flown
    first (2 more runs) and ``ValueError`` is raised unless the loop holds at ``lo`` and is lost at
    ``hi``. Returns a :class:`StabilityBoundary`.
    """
    veh, ctrl, scenario = _parameter_variation_setup(veh, ctrl, scenario)
    history = []

    def lost_at(s):
        res = simulate(case.apply(veh, s), ctrl, scenario, **sim_kwargs)
        flag = loop_lost(res)
        history.append((float(s), flag, float(res.t_end), SimResult[res.result] or "successful"))
        return flag

    if check_ends:
        if lost_at(lo):
            raise ValueError(f"stability_boundary: the loop is already lost at scale lo = {lo}.")
        if not lost_at(hi):
            raise ValueError(
                f"stability_boundary: the loop still holds at scale hi = {hi}; "
                "raise hi or choose a larger case."
            )
    for _ in range(int(n_iter)):
        mid = 0.5 * (lo + hi)
        if lost_at(mid):
            hi = mid
        else:
            lo = mid
    return StabilityBoundary(case=case, lo=float(lo), hi=float(hi), history=tuple(history))
