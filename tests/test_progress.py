"""The growing cluster's ETA: with a constant cost per cell-hour and exponential growth it
is exact, where wall/t·(T − t) (the old estimate) is far too low; it follows the observed
growth once the run has its own window, and stays finite and non-negative otherwise."""
import math

import pytest

from hpccell.progress import RATE_WINDOW_H, cell_hours_to_end, growth_eta


def _run(rate, cost, t_stop, dt=0.5, n0=1.0):
    """Rows (t, n, wall) of a population n0·e^{rt} (real-valued: the expected count) whose
    steps cost ``cost`` s per cell-hour, counted at each step's start."""
    rows, n, wall, t = [], n0, 0.0, 0.0
    while t < t_stop - 1e-12:
        wall += cost * n * dt
        t += dt
        n = n0 * math.exp(rate * t)
        rows.append((t, n, wall))
    return rows


def test_cell_hours_to_end():
    assert cell_hours_to_end(10, 0.0, 3.0) == pytest.approx(30.0)
    assert cell_hours_to_end(10, 0.1, 3.0) == pytest.approx(10 * (math.exp(0.3) - 1) / 0.1)
    assert cell_hours_to_end(10, -0.1, 3.0) == pytest.approx(10 * (1 - math.exp(-0.3)) / 0.1)
    assert cell_hours_to_end(10, 0.1, 0.0) == 0.0
    assert math.isfinite(cell_hours_to_end(10, 1.0, 1e6))


@pytest.mark.parametrize("t_now", [2.0, 30.0])  # the model's rate, then the observed one
def test_eta_is_exact_for_exponential_growth_at_a_constant_cost(t_now):
    r, cost, t_end = 0.058, 0.1, 60.0
    done, whole = _run(r, cost, t_now), _run(r, cost, t_end)
    truth = whole[-1][2] - done[-1][2]
    # the step cost is counted at the step's start: the integral's left Riemann sum
    eta = growth_eta(done, t_end, r)
    assert eta == pytest.approx(truth, rel=0.02)
    naive = done[-1][2] / t_now * (t_end - t_now)
    assert naive < 0.5 * truth  # what the step line printed before


def test_eta_follows_the_observed_growth_not_the_model_rate():
    # a confined cluster that stopped growing: the model's rate would project e^{0.058·30}
    rows = _run(0.0, 0.1, 40.0, n0=20.0)
    eta = growth_eta(rows, 70.0, 0.058)
    assert eta == pytest.approx(0.1 * 20 * 30.0, rel=1e-6)
    assert 40.0 >= RATE_WINDOW_H


def test_eta_edge_cases():
    assert math.isnan(growth_eta([], 10.0, 0.1))
    assert growth_eta([(10.0, 5, 3.0)], 10.0, 0.1) == 0.0
    one = growth_eta([(0.5, 1, 2.0)], 10.5, 0.0)  # one step: 2 s per cell-hour... per 0.5 h
    assert one == pytest.approx(2.0 / 0.5 * 10.0)
