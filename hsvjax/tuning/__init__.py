"""Gradient-based gain tuning: gain spaces, differentiable objectives, risk measures, any optax
optimiser, and the random-search baseline in the same framework.

The pieces::

    space = hj.tuning.hierarchical_space(ctrl)                    # which gains, their bounds
    obj = hj.tuning.Ensemble(hj.tuning.SimulationCost(scenario), vehicles,
                             risk=hj.tuning.CVaR(0.8))             # a risk measure object
    problem = hj.tuning.Problem(space, ctrl, obj)                  # loss(params, key) -> scalar
    res = hj.tuning.optimize(problem, optax.adam(0.05), steps=40, key=key)   # any optax optimiser
    base = hj.tuning.random_search(problem, n_samples=200, key=key)

Modules: :mod:`~hsvjax.tuning.spaces` (gain spaces), :mod:`~hsvjax.tuning.risk` (risk measures),
:mod:`~hsvjax.tuning.objectives` (simulation and Lyapunov costs, nominal and ensemble objectives),
:mod:`~hsvjax.tuning.lyapunov` (the Lyapunov-derivative criterion of the hierarchical laws and the
thesis' random gain search), :mod:`~hsvjax.tuning.optimize` (the loop, random search, evaluation).
"""

from .constrained import GoalResult as GoalResult
from .constrained import tune as tune

# --------------------------------------------------------------------------- tuning goals
from .envelope import DESIGN_POINTS as DESIGN_POINTS
from .envelope import ENVELOPE_POINTS as ENVELOPE_POINTS
from .envelope import LINEAR_EVAL_POINTS as LINEAR_EVAL_POINTS
from .envelope import OPERATING_LIMITS as OPERATING_LIMITS
from .envelope import EnvelopeObjective as EnvelopeObjective
from .envelope import EnvelopeValidation as EnvelopeValidation
from .envelope import default_schedule as default_schedule
from .envelope import envelope_objective as envelope_objective
from .envelope import envelope_runs as envelope_runs
from .envelope import gamma_step as gamma_step
from .envelope import linear_warm_start_objective as linear_warm_start_objective
from .envelope import normalised_rms as normalised_rms
from .envelope import run_limits as run_limits
from .envelope import run_scales as run_scales
from .envelope import speed_step as speed_step
from .envelope import validate as validate
from .envelope import with_run_limits as with_run_limits
from .families import FAMILY_NAMES as FAMILY_NAMES
from .families import GAINS_FORMAT as GAINS_FORMAT
from .families import LoadedGains as LoadedGains
from .families import controller_family as controller_family
from .families import load_gains as load_gains
from .families import save_gains as save_gains
from .goals import AtLeast as AtLeast
from .goals import AtMost as AtMost
from .goals import DiskMarginGoal as DiskMarginGoal
from .goals import ElevatorPeakGoal as ElevatorPeakGoal
from .goals import FlexibleDampingGoal as FlexibleDampingGoal
from .goals import Goal as Goal
from .goals import Minimize as Minimize
from .goals import OvershootGoal as OvershootGoal
from .goals import PhaseMarginGoal as PhaseMarginGoal
from .goals import SettlingTimeGoal as SettlingTimeGoal
from .goals import TrackingGoal as TrackingGoal
from .gradients import NATIVE_MAX_FORWARD as NATIVE_MAX_FORWARD
from .gradients import RUNTIME_MAX_FORWARD as RUNTIME_MAX_FORWARD
from .gradients import AbstractGradientMode as AbstractGradientMode
from .gradients import Auto as Auto
from .gradients import Forward as Forward
from .gradients import Reverse as Reverse
from .gradients import checkpoints_for as checkpoints_for
from .gradients import gradient_cost_ratio as gradient_cost_ratio
from .gradients import value_and_grad as value_and_grad
from .lyapunov import TRIMMABLE_ENVELOPE as TRIMMABLE_ENVELOPE
from .lyapunov import ConditionGrid as ConditionGrid
from .lyapunov import GainSearchResult as GainSearchResult
from .lyapunov import LyapunovCriterion as LyapunovCriterion
from .lyapunov import condition_grid as condition_grid
from .lyapunov import lyapunov_criterion as lyapunov_criterion
from .lyapunov import lyapunov_derivative as lyapunov_derivative
from .lyapunov import lyapunov_function as lyapunov_function
from .lyapunov import max_K2_original as max_K2_original
from .lyapunov import random_gain_search as random_gain_search
from .objectives import SEQUENTIAL_UP_TO as SEQUENTIAL_UP_TO
from .objectives import CostWeights as CostWeights
from .objectives import Ensemble as Ensemble
from .objectives import LyapunovCost as LyapunovCost
from .objectives import Nominal as Nominal
from .objectives import SimulationCost as SimulationCost
from .objectives import lyapunov_objective as lyapunov_objective
from .optimize import History as History
from .optimize import TuningResult as TuningResult
from .optimize import default_optimizer as default_optimizer
from .optimize import evaluate as evaluate
from .optimize import optimize as optimize
from .optimize import random_search as random_search
from .problem import Problem as Problem
from .risk import AbstractRisk as AbstractRisk
from .risk import CVaR as CVaR
from .risk import Mean as Mean
from .risk import PowerMean as PowerMean
from .risk import WorstCase as WorstCase
from .risk import cvar as cvar
from .schedules import CommandLimits as CommandLimits
from .schedules import LinearEnvelopeCost as LinearEnvelopeCost
from .schedules import linear_envelope_objective as linear_envelope_objective
from .schedules import scheduled_hierarchical_space as scheduled_hierarchical_space
from .schedules import scheduled_lqi_space as scheduled_lqi_space
from .spaces import HIERARCHICAL_RANGES as HIERARCHICAL_RANGES
from .spaces import HIERARCHICAL_WIDE as HIERARCHICAL_WIDE
from .spaces import RISE_BOUNDS as RISE_BOUNDS
from .spaces import GainSpace as GainSpace
from .spaces import feedback_linearization_space as feedback_linearization_space
from .spaces import hierarchical_space as hierarchical_space
from .spaces import rise_space as rise_space


def __getattr__(name):
    # deprecated spellings, kept for one release
    if name == "LyapunovObjective":
        import warnings

        warnings.warn(
            "hsvjax.tuning.LyapunovObjective is deprecated: use hsvjax.tuning.lyapunov_objective "
            "(the same function, named as a function).",
            DeprecationWarning,
            stacklevel=2,
        )
        return lyapunov_objective
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
