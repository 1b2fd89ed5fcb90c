"""Deprecated spellings kept for one release: each warns with the new name and gives the same
object; the goal classes are abstract or final (a goal missing its bound cannot be built)."""

import warnings

import pytest

from hsvjax import tuning as tu
from hsvjax.controllers import adaptive_backstepping, hierarchical


@pytest.mark.parametrize(
    "module, old, new",
    [
        (tu, "LyapunovObjective", "lyapunov_objective"),
        (hierarchical, "SEED_GAINS", "THESIS_GAINS"),
        (adaptive_backstepping, "SEED_GAINS", "SUN_GAINS"),
    ],
)
def test_old_name_warns_and_is_the_new_object(module, old, new):
    with pytest.warns(DeprecationWarning, match=new):
        obj = getattr(module, old)
    assert obj is getattr(module, new)


def test_unknown_name_is_still_an_attribute_error():
    with pytest.raises(AttributeError, match="no attribute"):
        tu.NoSuchThing  # noqa: B018


def test_minimize_is_a_goal_with_bound_zero_and_an_upper_sense():
    g = tu.Minimize(lambda c, v: c**2, scale=2.0)
    assert isinstance(g, tu.Goal)
    assert g.bound == 0.0 and g.upper is True
    # violation (value - 0) / scale on one vehicle, no risk aggregation
    assert float(g.violation(3.0, smooth=False)) == pytest.approx(4.5)
    assert tu.AtLeast(lambda c, v: c, bound=1.0).upper is False


def test_a_goal_without_its_bound_cannot_be_built():
    class Half(tu.Goal):
        vehicles: object = None
        risk: object = None
        scale: float = 1.0
        upper = True

        def measure(self, ctrl, veh, smooth):
            return ctrl

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(TypeError, match="bound"):
            Half()
