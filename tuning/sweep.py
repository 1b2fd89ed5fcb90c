"""Monte Carlo robustness study of the hierarchical controllers on the flight-path-angle step (the
set-up of the thesis' Chapter 5), 2 % and 20 % cases.

    python tuning/sweep.py                          # n = 3000 per case, results in runs/thesis_mc/
    python tuning/sweep.py --n 500 --cases new-2%   # one case, fewer runs
    python tuning/sweep.py --dask-workers 2         # chunks on a local Dask cluster
    python tuning/sweep.py --ad                     # also exact AD sensitivities at the nominal vehicle

The same study as ``hsvjax sweep`` (docs/cli.md), with the same flags.

Plant ``three_mode`` (the 50 %-fuel vehicle) perturbed by ``hj.uncertainty.table_5_1(level)`` (the
thesis' Table 5.1 mapped onto the curve-fitted model), scenario ``fpa_step`` (7 s, γ 0 → 1° at Mach
10). Every sampled plant is trimmed at its own start; the controllers are designed once, on the
nominal vehicle. Controllers:

* ``new``: the "new" law with the thesis' gains K = (0.025, 0.46, 3.8, 5.31) and α* from the nominal
  design (what a controller built once knows);
* ``newown``: the same law with α* from the run's own trim (``Hierarchical.new(..., own_trim=True)``);
* ``original``: the "original" law with K2 = 0.2 and the other gains the thesis': with its K2 = 0.46
  (and already with 0.3) the original law departs on the nominal plant within 2 s (it asks for
  ≈ 80° of elevator), so it is run with the largest K2 of 0.1, 0.2, 0.3, ... that flies the γ step.

Each case is one resumable ``hj.sweep`` folder (``runs/thesis_mc/<controller>-<level>``): stop the script
at any time and start it again to go on. Printed (and written to ``report.md`` in the output
folder): final γ and Mach statistics (the robustness thesis Tables 5.2, 5.5), the share within ±5/10/20 % of the
nominal run (Table 5.3), the significant regression coefficients (Tables 5.4, 5.6), failure
counts; figures ``fan_*.png`` and ``hist_*.png``; the statistics also in ``summary.json``.
"""

from __future__ import annotations

import sys

from hsvjax_cli import _sweep_job as job
from hsvjax_cli import sweep as flags

CASES = flags.CASES
controllers = job.controllers
report = job.report


def main(argv=None):
    p, args = flags.parse_args(argv, description=__doc__.splitlines()[0])
    return job.main(p, args)


if __name__ == "__main__":
    sys.exit(main())
