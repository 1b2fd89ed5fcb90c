"""Uncertainty models: declarative distributions over a vehicle's coefficients.

A :class:`Model` is a list of uncertain inputs. Each input has a *name* (a column of the sweep's
parameter table and of the regression), a *distribution*, and a rule that puts a drawn value into
the vehicle:

* :class:`Param` (``how="scale"``, the default) multiplies one or more vehicle fields by the drawn
  factor (nominal 1; "normal, sigma = 2 % of nominal" is ``Normal(1.0, 0.02)``), ``how="set"``
  replaces them, ``how="add"`` adds to them. ``fields`` are vehicle field names (see
  :data:`hsvjax.FIELDS`), entries of an array field (``"beta[0,2,4,6]"``, ``"zeta[0]"``) or named
  coefficient groups of :data:`GROUPS` (``"lift"`` = every ``CL_*``, ``"thrust_phi"`` = the four
  Φ-proportional thrust coefficients, ...).
* :class:`CorrelatedNormal` draws several scale factors jointly (a correlation matrix).
* :class:`Derived` maps a physical quantity onto several fields through a function: the fuel
  fraction onto ``m`` and ``Iyy`` (:func:`fuel_fraction`) and the structural temperature onto the
  mode frequencies (:func:`structural_temperature`).

Sampling is reproducible and order-independent: the values of sample ``i`` depend only on the key
and ``i`` (``jax.random.fold_in(key, i)``, then ``fold_in`` by the input's position), so a sweep
draws the same numbers however it is split into chunks or across machines. Quasi-random tables
(:class:`Sobol`, :class:`LatinHypercube` of :mod:`~hsvjax.uncertainty.samplers`, through each input's
inverse CDF) draw the rows of a set of ``n``: row ``i`` from ``(key, i, n)``.

The "nominal" value of an input is its distribution's centre (the mean of a normal, the midpoint
of a uniform, the median of a lognormal) unless given; the nominal run of a sweep applies every
input at its nominal value — the thesis' "trajectory with the standard deviation set to zero". In
:func:`table_5_1` the uniform inputs have the nominal values that leave the vehicle unchanged (50 %
fuel, the 700 °F reference temperature, the lower heating value), so the nominal run is the
unperturbed design vehicle the controllers were built for.

:func:`table_5_1` is Table 5.1 of the robustness thesis on hierarchical control
(docs/references.md) mapped onto the curve-fitted model (see its docstring).

Modules: :mod:`~hsvjax.uncertainty.distributions`, :mod:`~hsvjax.uncertainty.models` (inputs,
groups, the model), :mod:`~hsvjax.uncertainty.tables` (the physical mappings and the thesis'
table). Sweeps over a model: :func:`hsvjax.sweep`; their statistics: :mod:`hsvjax.stats`.
"""

from .distributions import Distribution as Distribution
from .distributions import LogNormal as LogNormal
from .distributions import Normal as Normal
from .distributions import Uniform as Uniform
from .models import GROUPS as GROUPS
from .models import CorrelatedNormal as CorrelatedNormal
from .models import Derived as Derived
from .models import Input as Input
from .models import Model as Model
from .models import Param as Param
from .models import apply_inputs as apply_inputs
from .models import normal as normal
from .models import scale_model as scale_model
from .models import uniform as uniform
from .samplers import AbstractQuasiRandom as AbstractQuasiRandom
from .samplers import AbstractSampler as AbstractSampler
from .samplers import LatinHypercube as LatinHypercube
from .samplers import MonteCarlo as MonteCarlo
from .samplers import Sobol as Sobol
from .tables import EMPTY_MASS_FRACTION as EMPTY_MASS_FRACTION
from .tables import NOMINAL_FUEL_FRACTION as NOMINAL_FUEL_FRACTION
from .tables import THERMAL_MEAN_T as THERMAL_MEAN_T
from .tables import THERMAL_OMEGA as THERMAL_OMEGA
from .tables import fuel_fraction as fuel_fraction
from .tables import fuel_mass_map as fuel_mass_map
from .tables import fuel_scale as fuel_scale
from .tables import mode_frequencies as mode_frequencies
from .tables import structural_temperature as structural_temperature
from .tables import table_5_1 as table_5_1
from .tables import temperature_mode_map as temperature_mode_map
