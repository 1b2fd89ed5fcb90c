"""Controller families the tuning jobs know by name, and self-describing gains files.

A *family* builds, from a vehicle, the controller a paper designed and the gain space that tunes it
(:func:`controller_family`). A gains file (:func:`save_gains`) records the family, the gains, the
space's bounds and free gains, the scenario, the key, the vehicle itself and the versions, so that
:func:`load_gains` rebuilds the same controller in another process: the round trip flies the same
run.

The families:

* ``hierarchical_new`` / ``hierarchical_original``: the hierarchical controller of the robustness
  thesis (its "new" and "original" structures), gains K1…K4;
* ``feedback_linearization``: Parker et al. 2007's feedback linearization, tuned through its LQR
  weights (log10);
* ``backstepping``: Sun et al.'s adaptive backstepping with input saturation, on the
  lift-cancelling canard gang;
* ``output_feedback``: Hou et al. 2015's output-feedback dynamic surface control.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import platform
from collections.abc import Callable

import jax.numpy as jnp
import numpy as np

from .. import scenarios as _scenarios
from .._vehicle import Vehicle
from .._vehicle_io import vehicle_from_dict, vehicle_to_dict
from .optimize import _atomic
from .spaces import GainSpace, feedback_linearization_space, hierarchical_space

__all__ = [
    "FAMILY_NAMES",
    "GAINS_FORMAT",
    "LoadedGains",
    "controller_family",
    "load_gains",
    "save_gains",
]

#: the format tag of a gains file written by :func:`save_gains`
GAINS_FORMAT = "hsvjax-gains/1"


def _hierarchical(structure: str):
    def build(veh, bounds, scenario):
        from ..controllers import Hierarchical

        ctrl = Hierarchical.new(veh) if structure == "new" else Hierarchical.original(veh)
        return ctrl, hierarchical_space(ctrl, bounds=bounds)

    return build


def _feedback_linearization(veh, bounds, scenario):
    from ..controllers import FeedbackLinearization

    if bounds is not None:  # the space holds log10 weights within one pair of bounds
        pairs = {tuple(b) for b in bounds.values()}
        if len(pairs) != 1:
            raise ValueError(
                "feedback_linearization: its weights share one pair of (log10) bounds; got "
                f"{bounds}."
            )
        lo, hi = pairs.pop()
        space = feedback_linearization_space(veh, weight_bounds=(10.0**lo, 10.0**hi))
    else:
        space = feedback_linearization_space(veh)
    return FeedbackLinearization.parker2007(veh), space


def _backstepping(veh, bounds, scenario):
    from ..controllers import AdaptiveBackstepping
    from ..controllers.adaptive_backstepping import GAIN_BOUNDS, with_gains

    ctrl = AdaptiveBackstepping.sun(_scenarios.altitude_profile_vehicle(veh))
    return ctrl, GainSpace(
        ctrl.gains.as_dict(), GAIN_BOUNDS if bounds is None else bounds, with_gains
    )


def _output_feedback(veh, bounds, scenario):
    from ..controllers import OUTPUT_FEEDBACK_GAIN_BOUNDS, OutputFeedbackDSC, with_gains

    ctrl = OutputFeedbackDSC.hou2015(veh, scenario=scenario)
    b = OUTPUT_FEEDBACK_GAIN_BOUNDS if bounds is None else bounds
    return ctrl, GainSpace(ctrl.tunable_gains(), b, with_gains)


@dataclasses.dataclass(frozen=True)
class _Family:
    build: Callable
    scenario: str  # the scenario the family is flown on unless told otherwise


_FAMILIES = {
    "hierarchical_new": _Family(_hierarchical("new"), "fpa_step"),
    "hierarchical_original": _Family(_hierarchical("original"), "fpa_step"),
    "feedback_linearization": _Family(_feedback_linearization, "parker_climb"),
    "backstepping": _Family(_backstepping, "altitude_profile"),
    "output_feedback": _Family(_output_feedback, "climb_output_feedback"),
}

#: the names :func:`controller_family` takes
FAMILY_NAMES = tuple(_FAMILIES)


def _family(name: str) -> _Family:
    if name not in _FAMILIES:
        raise ValueError(f"unknown controller family {name!r}; the families are {FAMILY_NAMES}.")
    return _FAMILIES[name]


def controller_family(
    name: str, veh: Vehicle, *, bounds: dict | None = None, scenario=None
) -> tuple[object, GainSpace, object]:
    """``(controller, gain space, scenario)`` of the family ``name`` (one of :data:`FAMILY_NAMES`)
    designed on ``veh``. ``bounds`` replaces the space's default bounds (the names the family's
    space knows); ``scenario`` (an ``hj.scenarios`` name or a ``Scenario``) replaces the family's
    default scenario. ``ValueError`` for an unknown family or scenario."""
    fam = _family(name)
    if scenario is None:
        scenario = fam.scenario
    if isinstance(scenario, str):
        scenario = _scenarios.get(scenario)
    ctrl, space = fam.build(veh, bounds, scenario)
    return ctrl, space, scenario


def _versions() -> dict:
    import diffrax
    import jax

    from .. import __version__

    return dict(
        hsvjax=__version__,
        jax=jax.__version__,
        diffrax=diffrax.__version__,
        numpy=np.__version__,
        python=platform.python_version(),
    )


def _json_bound(b: float):
    return b if math.isfinite(b) else ("inf" if b > 0 else "-inf")


def _read_bound(b) -> float:
    if b in ("inf", "-inf"):
        return math.inf if b == "inf" else -math.inf
    return float(b)


def save_gains(
    path,
    family: str,
    gains: dict,
    veh: Vehicle,
    *,
    space: GainSpace | None = None,
    scenario=None,
    key: int | None = None,
    extra: dict | None = None,
) -> dict:
    """Write a self-describing gains file (JSON) and return what was written.

    It records the family (one of :data:`FAMILY_NAMES`), every gain of ``gains`` (names and values,
    scalars or arrays), the space's bounds and free gains (``space``, default the family's), the
    scenario's name, the random key the run used, the design vehicle (every field, as
    :func:`hsvjax.vehicle_to_dict` writes it), the versions of hsvjax, JAX, diffrax, numpy and
    Python, and any JSON-ready ``extra`` (e.g. the costs before and after). :func:`load_gains` reads
    it back into the controller.
    """
    fam = _family(family)
    scen_name = fam.scenario if scenario is None else getattr(scenario, "name", scenario)
    if space is None:
        space = controller_family(family, veh, scenario=scen_name)[1]
    space._check(gains, where="save_gains")
    data = dict(
        format=GAINS_FORMAT,
        family=family,
        scenario=scen_name,
        key=key,
        gains={k: np.asarray(v, dtype=float).tolist() for k, v in gains.items()},
        bounds={k: [_json_bound(lo), _json_bound(hi)] for k, (lo, hi) in space.bounds.items()},
        free=list(space.free),
        versions=_versions(),
        vehicle=vehicle_to_dict(veh),
    )
    if extra:
        clash = set(extra) & set(data)
        if clash:
            raise ValueError(f"save_gains: extra may not hold the keys {sorted(clash)}.")
        data.update(extra)
    try:
        text = json.dumps(data, indent=2, allow_nan=False)
    except ValueError:
        raise ValueError(
            "save_gains: a gain or an extra value is not finite (NaN or inf); a gains file holds "
            "finite numbers only."
        ) from None
    with _atomic(path) as f:
        f.write(text)
    return data


@dataclasses.dataclass(frozen=True)
class LoadedGains:
    """What :func:`load_gains` read: the rebuilt controller (``ctrl``, carrying the saved gains),
    its gain space (starting at the saved gains), the scenario, the design vehicle, the gains, the
    family's name, and the whole file (``data``: key, versions and any extras)."""

    ctrl: object
    space: GainSpace
    scenario: _scenarios.Scenario
    vehicle: Vehicle
    gains: dict
    family: str
    data: dict

    def __str__(self) -> str:
        g = ", ".join(
            f"{k}={np.array2string(np.asarray(v), precision=4)}" for k, v in self.gains.items()
        )
        return f"{self.family} on {self.vehicle.name!r}, scenario {self.scenario.name!r}: {g}"


def load_gains(path, *, veh: Vehicle | None = None) -> LoadedGains:
    """Read a gains file written by :func:`save_gains` and rebuild its controller.

    The controller is designed again on the file's vehicle (or on ``veh``, to put the saved gains
    into the same family designed on another vehicle) and given the saved gains, within the saved
    bounds. ``ValueError`` naming what to change for a file that is not a gains file, a format this
    version does not read, an unknown family or gain names the family does not have.
    """
    path = os.fspath(path)
    try:
        with open(path) as f:
            data = json.load(f)
    except (OSError, ValueError) as err:
        raise ValueError(f"load_gains: cannot read {path} as JSON ({err}).") from None
    if not isinstance(data, dict) or "format" not in data:
        raise ValueError(
            f"load_gains: {path} is not a gains file of hsvjax.tuning.save_gains (it has no "
            "'format'); write it again with save_gains or hsvjax tune."
        )
    if data["format"] != GAINS_FORMAT:
        raise ValueError(
            f"load_gains: {path} has format {data['format']!r}; this hsvjax reads {GAINS_FORMAT!r}."
        )
    for k in ("family", "gains", "bounds", "free", "vehicle", "scenario"):
        if k not in data:
            raise ValueError(f"load_gains: {path} lacks {k!r}; write it again with save_gains.")
    vehicle = vehicle_from_dict(data["vehicle"]) if veh is None else veh
    bounds = {k: (_read_bound(lo), _read_bound(hi)) for k, (lo, hi) in data["bounds"].items()}
    ctrl0, space, scenario = controller_family(
        data["family"], vehicle, bounds=bounds, scenario=data["scenario"]
    )
    gains = {k: jnp.asarray(v, dtype=float) for k, v in data["gains"].items()}
    space = space.with_initial(gains).with_free(tuple(data["free"]))
    ctrl = space.with_gains(ctrl0, gains)
    return LoadedGains(ctrl, space, scenario, vehicle, gains, data["family"], data)
