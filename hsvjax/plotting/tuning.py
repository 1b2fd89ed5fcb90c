"""Convergence of tuning runs against the budget they used."""

from __future__ import annotations

import warnings

import numpy as np

__all__ = ["budget_curve"]


def budget_curve(ax, runs, budget, *, color=None, label=None, n: int = 200):
    """Best cost so far against the budget used, over several runs (seeds) of one method: the
    median as a line and the min-max range as a band.

    Arguments:
        ax: the Axes to draw on.
        runs: a list of ``(units, best)`` pairs, one per run: the cumulative budget (e.g. in
            objective-evaluation equivalents) after each iteration and the best cost by then.
        budget: the right end of the budget axis; ``n`` grid points from 1 to it.
        color, label: line colour and legend label (the run count is appended).

    Before a run's first iteration the curve is undefined (NaN) and left out. Returns the
    ``(grid, median)`` arrays.
    """
    grid = np.linspace(1, budget, n)
    curves = []
    for units, best in runs:
        u, b = np.asarray(units), np.asarray(best)
        idx = np.searchsorted(u, grid, side="right") - 1
        curves.append(np.where(idx >= 0, b[np.clip(idx, 0, None)], np.nan))
    curves = np.asarray(curves)
    with warnings.catch_warnings():  # grid points before every run's first iteration: all NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        lo, mid, hi = (f(curves, 0) for f in (np.nanmin, np.nanmedian, np.nanmax))
    text = None if label is None else f"{label} (median of {len(curves)})"
    (line,) = ax.plot(grid, mid, color=color, label=text)
    ax.fill_between(grid, lo, hi, color=line.get_color(), alpha=0.2)
    return grid, mid
