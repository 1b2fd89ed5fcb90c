"""hsvjax: a differentiable JAX simulator of a flexible air-breathing hypersonic vehicle.

Call ``hsvjax.enable_x64()`` (or set ``jax_enable_x64``) at program start: the library works in
float64 and refuses to build a vehicle without it. Importing hsvjax changes nothing in the process
(no XLA flag, no JAX option): call ``hsvjax.prefer_sequential_scheduler()`` at program start, before
the first computation, for XLA's CPU scheduler without its concurrency optimisation (the setting
hsvjax's solver loops run best with), and see the other ``prefer_*`` calls.
"""

import importlib.metadata as _metadata

from . import atmosphere as atmosphere
from . import presets as presets
from ._config import enable_compilation_cache as enable_compilation_cache
from ._config import enable_x64 as enable_x64
from ._config import prefer_compile_speed as prefer_compile_speed
from ._config import prefer_native_loops as prefer_native_loops
from ._config import prefer_sequential_scheduler as prefer_sequential_scheduler
from ._config import prefer_single_thread as prefer_single_thread
from ._dynamics import AbstractSaturation as AbstractSaturation
from ._dynamics import Forces as Forces
from ._dynamics import HardClip as HardClip
from ._dynamics import Inputs as Inputs
from ._dynamics import NoClip as NoClip
from ._dynamics import SmoothClip as SmoothClip
from ._dynamics import State as State
from ._dynamics import as_saturation as as_saturation
from ._dynamics import dynamics as dynamics
from ._dynamics import forces as forces
from ._dynamics import output as output
from ._dynamics import outputs as outputs
from ._dynamics import smooth_clip as smooth_clip
from ._dynamics import state_names as state_names
from ._trim import FlightCondition as FlightCondition
from ._trim import TrimPoint as TrimPoint
from ._trim import TrimResult as TrimResult
from ._trim import trim as trim
from ._vehicle import FIELDS as FIELDS
from ._vehicle import Vehicle as Vehicle
from ._vehicle import deg as deg
from ._vehicle import rad as rad
from ._vehicle_io import VEHICLE_FORMAT_VERSION as VEHICLE_FORMAT_VERSION
from ._vehicle_io import describe as describe
from ._vehicle_io import load_vehicle as load_vehicle
from ._vehicle_io import save_vehicle as save_vehicle
from ._vehicle_io import vehicle_from_dict as vehicle_from_dict
from ._vehicle_io import vehicle_to_dict as vehicle_to_dict

try:
    __version__ = _metadata.version("hsvjax")
except _metadata.PackageNotFoundError:  # a source tree that is not installed
    __version__ = "0+unknown"
from . import controllers as controllers
from . import plotting as plotting
from . import references as references
from . import scenarios as scenarios
from . import stats as stats
from . import studies as studies
from . import thermoelastic as thermoelastic
from . import tuning as tuning
from . import uncertainty as uncertainty
from ._closed_loop import ClosedLoopModel as ClosedLoopModel
from ._closed_loop import closed_loop_linearization as closed_loop_linearization
from ._closed_loop import closed_loop_model as closed_loop_model
from ._closed_loop import has_integral_action as has_integral_action
from ._dynamics import TYPICAL_SCALES as TYPICAL_SCALES
from ._dynamics import typical_scale as typical_scale
from ._frequency import FrequencyResponse as FrequencyResponse
from ._frequency import default_frequencies as default_frequencies
from ._frequency import frequency_response as frequency_response
from ._frequency import singular_values as singular_values
from ._linearize import FlightPathResponse as FlightPathResponse
from ._linearize import Linearization as Linearization
from ._linearize import flight_path_response as flight_path_response
from ._linearize import linearize as linearize
from ._loops import LoopTransfer as LoopTransfer
from ._loops import feedback as feedback
from ._loops import loop_at_a_time as loop_at_a_time
from ._loops import loop_transfer as loop_transfer
from ._loops import sensitivity as sensitivity
from ._margins import DiskMargins as DiskMargins
from ._margins import Margins as Margins
from ._margins import disk_gain_phase as disk_gain_phase
from ._margins import disk_margins as disk_margins
from ._margins import loop_disk_margins as loop_disk_margins
from ._margins import loop_margins as loop_margins
from ._margins import smooth_disk_margin as smooth_disk_margin
from ._margins import smooth_min as smooth_min
from ._margins import stability_margins as stability_margins
from ._metrics import TrackingErrors as TrackingErrors
from ._metrics import loop_lost as loop_lost
from ._metrics import tracking_errors as tracking_errors
from ._modes import Modes as Modes
from ._modes import flexible_mode_damping as flexible_mode_damping
from ._modes import modal_damping as modal_damping
from ._riccati import care as care
from ._riccati import lqr as lqr
from ._simulate import SimResult as SimResult
from ._simulate import Simulation as Simulation
from ._simulate import simulate as simulate
from ._simulate import simulate_ensemble as simulate_ensemble
from ._step_info import SmoothStepInfo as SmoothStepInfo
from ._step_info import StepInfo as StepInfo
from ._step_info import smooth_step_info as smooth_step_info
from ._step_info import step_info as step_info
from ._sweep import sweep as sweep
from ._sweep_store import SweepResult as SweepResult
from ._sweep_store import load_sweep as load_sweep
from ._zeros import PoleZero as PoleZero
from ._zeros import poles_zeros as poles_zeros
from ._zeros import transmission_zeros as transmission_zeros
