"""Plots in the ``ax=`` style: every function draws on the Axes (or array of Axes) it is given, or
makes a new figure with ``matplotlib.pyplot`` when ``ax``/``axes`` is ``None``. Nothing here selects a
backend or changes ``rcParams``.

* pole/zero maps: :func:`pzmap`, :func:`pzmap_inset`, :func:`plot_kec_sweep`;
* time histories: :func:`plot_time_histories`, :func:`plot_tracking_errors`;
* Monte Carlo sweeps: :func:`fan`, :func:`histogram`, :func:`sensitivity_bars`;
* frequency domain: :func:`bode_plot`, :func:`nyquist_plot`, :func:`nichols_plot`,
  :func:`sigma_plot`, :func:`annotate_margins`, :func:`root_locus`;
* tuning: :func:`budget_curve` (best cost so far against the budget, over seeds).
"""

from .frequency import annotate_margins as annotate_margins
from .frequency import bode_plot as bode_plot
from .frequency import nichols_plot as nichols_plot
from .frequency import nyquist_plot as nyquist_plot
from .frequency import root_locus as root_locus
from .frequency import sigma_plot as sigma_plot
from .pzmap import pzmap as pzmap
from .pzmap import pzmap_inset as pzmap_inset
from .studies import plot_kec_sweep as plot_kec_sweep
from .sweeps import fan as fan
from .sweeps import histogram as histogram
from .sweeps import sensitivity_bars as sensitivity_bars
from .time_histories import plot_time_histories as plot_time_histories
from .time_histories import plot_tracking_errors as plot_tracking_errors
from .tuning import budget_curve as budget_curve
