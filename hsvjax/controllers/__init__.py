"""Controllers: the interface (:class:`Controller`) and the papers' controller families (docs/references.md)."""

from ._fuzzy import FuzzyBasis as FuzzyBasis
from ._fuzzy import FuzzyPartition as FuzzyPartition
from ._fuzzy import hou2015_basis as hou2015_basis
from ._observers import AbstractAlphaObserver as AbstractAlphaObserver
from ._observers import AbstractReducedOrderObserver as AbstractReducedOrderObserver
from ._observers import ExtendedStateObserver as ExtendedStateObserver
from ._observers import ReducedOrderObserver as ReducedOrderObserver
from ._observers import SlidingModeObserver as SlidingModeObserver
from ._observers import UncompensatedReducedOrderObserver as UncompensatedReducedOrderObserver
from ._observers import design_model as design_model
from ._observers import fal as fal
from .adaptive_backstepping import AdaptiveBackstepping as AdaptiveBackstepping
from .adaptive_backstepping import AdaptiveBacksteppingGains as AdaptiveBacksteppingGains
from .adaptive_backstepping import LinearAuxiliary as LinearAuxiliary
from .adaptive_backstepping import LinearFilter as LinearFilter
from .adaptive_backstepping import NoAuxiliary as NoAuxiliary
from .adaptive_backstepping import TanhFilter as TanhFilter
from .anti_windup import BackCalculation as BackCalculation
from .base import Controller as Controller
from .base import OpenLoop as OpenLoop
from .base import measure as measure
from .feedback_linearization import FeedbackLinearization as FeedbackLinearization
from .feedback_linearization import FLState as FLState
from .hierarchical import Hierarchical as Hierarchical
from .hierarchical import HierarchicalGains as HierarchicalGains
from .hierarchical import NewHierarchical as NewHierarchical
from .hierarchical import OriginalHierarchical as OriginalHierarchical
from .lqr import LQI as LQI
from .lqr import LQIDesign as LQIDesign
from .lqr import bryson_weights as bryson_weights
from .lqr import lqi_gains as lqi_gains
from .output_feedback import GAIN_BOUNDS as OUTPUT_FEEDBACK_GAIN_BOUNDS  # noqa: F401  (public name)
from .output_feedback import OutputFeedbackDSC as OutputFeedbackDSC
from .output_feedback import OutputFeedbackGains as OutputFeedbackGains
from .output_feedback import OutputFeedbackState as OutputFeedbackState
from .output_feedback import YoungWeights as YoungWeights
from .output_feedback import hou2015_gains as hou2015_gains
from .output_feedback import stability_conditions as stability_conditions
from .output_feedback import with_gains as with_gains
from .rise import RISE as RISE
from .rise import WILCOX2010_B0 as WILCOX2010_B0
from .rise import AbstractSwitch as AbstractSwitch
from .rise import RISEDesign as RISEDesign
from .rise import RISEGains as RISEGains
from .rise import RISEState as RISEState
from .rise import Sign as Sign
from .rise import Tanh as Tanh
from .rise import printed_b0 as printed_b0
from .scheduled import AbstractInterpolation as AbstractInterpolation
from .scheduled import AbstractScheduling as AbstractScheduling
from .scheduled import Bilinear as Bilinear
from .scheduled import MachAltitude as MachAltitude
from .scheduled import MachQbar as MachQbar
from .scheduled import NormalizedRBF as NormalizedRBF
from .scheduled import ScheduledHierarchical as ScheduledHierarchical
from .scheduled import ScheduledLQI as ScheduledLQI


def __getattr__(name):
    # deprecated spellings, kept for one release
    if name == "SmoothRISE":
        from . import rise

        return rise.__getattr__(name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
