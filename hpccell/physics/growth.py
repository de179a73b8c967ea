"""Growth laws g(age): continuous, monotonically increasing from 1 to G (docs/model.md §1).

``linear``: g = 1 + (G − 1) min(a/T, 1); ``smooth``: g = 1 + (G − 1) s²(3 − 2s) with
s = min(a/T, 1) (C¹, zero rate at both ends); ``none``: g = 1. Age a and duration T in
hours; G = growth.final (the linear stretch, volume grows by G³).
"""
from __future__ import annotations

import numpy as np

LAWS = ("none", "linear", "smooth")


def growth_factor(law: str, age, final: float, duration: float):
    a = np.asarray(age, dtype=float)
    if law == "none":
        return np.ones_like(a)
    s = np.clip(a / duration, 0.0, 1.0)
    if law == "linear":
        return 1.0 + (final - 1.0) * s
    if law == "smooth":
        return 1.0 + (final - 1.0) * s * s * (3.0 - 2.0 * s)
    raise ValueError(f"unknown growth law {law!r}; expected one of {', '.join(LAWS)}")
