"""Time-to-finish estimates for the step lines of long runs.

A growing cluster's cost per simulated hour grows with its cell count, so the wall time
so far over the simulated time so far (the estimate of a run whose cost per step is
constant) is far too low: the main job printed "ETA 6 s" with 30 s still to go. The
estimate here takes the recent cost per cell-hour and the cell count the recent growth
(or, early on, the hazards' growth rate) projects to the end time. It stays a lower bound
where the cost per cell-hour itself rises with N (it does, slowly: docs/lifecycle.md).
"""
from __future__ import annotations

import math

#: the steps whose cost per cell-hour is taken as the current one
COST_WINDOW_STEPS = 10
#: the shortest simulated window (h) over which the observed growth rate is measured
RATE_WINDOW_H = 5.0


def cell_hours_to_end(n: float, rate: float, hours: float) -> float:
    """∫₀ᴴ n e^{r s} ds, the cell-hours of a population of n cells growing at rate r (1/h)
    over the next H hours (r may be 0 or negative)."""
    if hours <= 0.0:
        return 0.0
    x = max(min(rate * hours, 50.0), -50.0)
    if abs(x) < 1e-8:
        return n * hours
    return n * math.expm1(x) / x * hours


def growth_eta(rows, t_end: float, model_rate: float) -> float:
    """Seconds left to ``t_end`` for a growing cluster, from its series rows
    (time h, cells, ..., wall s last; one per accepted step, as GrowingClusterRun keeps them).

    Parameters
    ----------
    rows : sequence of tuples
        The run's series so far: ``row[0]`` the time (h), ``row[1]`` the cells at the
        step's end, ``row[-1]`` the wall time (s) since the run began.
    t_end : float
        The end time (h).
    model_rate : float
        The population growth rate the hazards imply (1/h; 0 if the cells never divide),
        used until the run has a window of RATE_WINDOW_H hours (or one doubling time,
        whichever is longer) to measure its own.

    Returns
    -------
    float
        The estimated wall seconds to ``t_end``: the cost per cell-hour of the last
        COST_WINDOW_STEPS steps times the cell-hours the growth rate projects.
    """
    if not rows:
        return math.nan
    t, n = float(rows[-1][0]), float(rows[-1][1])
    if t >= t_end:
        return 0.0
    if len(rows) == 1:  # the first step: its cells at its end stand for those at its start
        wall, cell_h = float(rows[0][-1]), n * t
    else:
        w = [(float(r[0]), float(r[1]), float(r[-1])) for r in rows[-(COST_WINDOW_STEPS + 1):]]
        wall = w[-1][2] - w[0][2]
        cell_h = sum(a[1] * (b[0] - a[0]) for a, b in zip(w[:-1], w[1:]))
    if cell_h <= 0.0 or wall <= 0.0:
        return math.nan
    cost = wall / cell_h  # s per cell-hour
    window = max(RATE_WINDOW_H, math.log(2.0) / model_rate if model_rate > 0 else 0.0)
    rate = model_rate
    if t >= window:
        then = next((r for r in reversed(rows) if float(r[0]) <= t - window), None)
        if then is not None and float(then[1]) > 0 and n > 0:
            rate = math.log(n / float(then[1])) / (t - float(then[0]))
    return cost * cell_hours_to_end(n, rate, t_end - t)
