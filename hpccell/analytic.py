"""Closed-form checks of docs/model.md §6 (units: µm, kPa, nN)."""
from __future__ import annotations

import numpy as np
from scipy.optimize import brentq


def young_poisson(lam: float, mu: float) -> tuple[float, float]:
    return mu * (3 * lam + 2 * mu) / (lam + mu), lam / (2 * (lam + mu))


def hertz_force(strain, radius: float, lam: float, mu: float):
    """Sphere of radius R between rigid plates, relative diameter change ε = Δ/2R:
    F = (4/3) E/(1 − ν²) √R (Δ/2)^{3/2} (nN)."""
    E, nu = young_poisson(lam, mu)
    delta = np.asarray(strain, dtype=float) * 2.0 * radius
    return 4.0 / 3.0 * E / (1 - nu**2) * np.sqrt(radius) * (delta / 2.0) ** 1.5


def confined_growth_stress(g: float, lam: float, mu: float) -> float:
    """Pressure-free cell grown by g with its surface held: σ = g³[μ(g⁻² − 1) − 3λ ln g] I.

    (docs/model.md §6, the Cauchy stress of F_d = I/g, expressed per reference volume.)"""
    return g**3 * (mu * (g**-2 - 1.0) - 3.0 * lam * np.log(g))


def uniaxial_lateral_stretch(stretch: float, lam: float, mu: float) -> float:
    """Lateral stretch λ₂ of homogeneous uniaxial stretch λ₁ with free lateral faces:
    μ(λ₂² − 1) + λ ln(λ₁ λ₂²) = 0."""
    f = lambda l2: mu * (l2**2 - 1.0) + lam * np.log(stretch * l2**2)  # noqa: E731
    return brentq(f, 1e-6, 10.0, xtol=1e-15, rtol=1e-15)
