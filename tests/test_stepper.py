"""The growing cluster's step control (hpccell/stepper.py AdaptiveControl): equal steps to
the next tick, halving on rejection, growth after easy steps only."""
import pytest

from hpccell.scene import load_scene
from hpccell.stepper import AdaptiveControl, Clock


def _control(*sets):
    return AdaptiveControl(load_scene("cluster", list(sets)).time)


def test_the_time_to_the_tick_is_split_evenly_and_dt_max_caps_it():
    c = _control("time.dt_max=1.0")
    clock = Clock(t=0.0, dt=0.375)
    assert c.step_length(clock, 0.5) == pytest.approx(0.25)
    clock = Clock(t=0.0, dt=5.0)
    assert c.step_length(clock, 3.0) == pytest.approx(1.0) and clock.dt == 1.0


def test_rejection_halves_and_only_easy_steps_grow_by_default():
    c = _control("time.grow=1.5", "time.easy_its=8")
    clock = Clock(dt=0.5)
    c.rejected(clock, 0.5)
    assert clock.dt == 0.25
    for _ in range(10):  # hard steps never grow Δt back
        c.accepted(clock, 20)
    assert clock.dt == 0.25
    c.accepted(clock, 8)
    assert clock.dt == pytest.approx(0.375)
    assert c.exhausted(1.5e-4) and not c.exhausted(3e-4)  # dt_min 1e-4
