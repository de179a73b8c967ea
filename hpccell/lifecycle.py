"""The life cycle of a cell (MODEL.md §5): growing, quiescent, dividing, dead — pure
numpy/scipy, no PETSc, no MPI.

Decisions are taken once per accepted step for every cell, from its age a, its mean
pressure p and the step length Δt:

* quiescence: p > p_q makes a growing cell quiescent (its age clock and growth stop);
  p ≤ p_q makes it grow again;
* division: a growing cell with a ≥ a_min divides with probability 1 − exp(−k Δt), k the
  division hazard: ``lifecycle.division_rate`` (cycle = "exponential"), or the hazard of
  a gamma-distributed cycle time (cycle = "gamma": shape, mean) above a_min;
* death: probability 1 − exp(−k_d Δt), k_d = death_rate + death_slope · ⟨p − p_d⟩.

Randomness is counter-based: the uniform number for (cell id, step, purpose) is a hash
of (seed, purpose, cell id, step) (:func:`uniform`), so a decision depends on nothing
but those four numbers — not on the rank count, the order of the
cells, or a restart. Daughters' ids are assigned in order of their mothers' ids from a
counter every rank holds (:func:`assign_ids`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

GROWING, QUIESCENT, DIVIDING, DEAD = 0, 1, 2, 3
PURPOSE = {"divide": 1, "die": 2, "initial_age": 3}


def _mix(z: np.ndarray) -> np.ndarray:
    """SplitMix64's finaliser (a bijective 64-bit mix; uint64 arithmetic wraps)."""
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


def uniform(seed: int, cell_ids, step: int, purpose: str) -> np.ndarray:
    """One U[0, 1) number per cell id for (seed, id, step, purpose); order-independent.

    A counter-based generator: the number is a hash of the four integers (SplitMix64
    rounds chained over seed, purpose, id and step), vectorised over the ids, so it costs
    the same for one cell or 10⁵ and needs no state to save or restore."""
    ids = np.asarray(cell_ids, dtype=np.int64).ravel().astype(np.uint64)
    with np.errstate(over="ignore"):
        h = _mix(np.full(len(ids), np.uint64(seed) + np.uint64(0x9E3779B97F4A7C15), dtype=np.uint64))
        h = _mix(h ^ np.uint64(PURPOSE[purpose]))
        h = _mix(h ^ ids)
        h = _mix(h ^ np.uint64(step))
    return (h >> np.uint64(11)).astype(np.float64) * (1.0 / 9007199254740992.0)


@dataclass(frozen=True)
class Rates:
    """The scene's life-cycle parameters (``[lifecycle]``), hours and kPa."""
    seed: int = 1
    min_age: float = 10.0
    cycle: str = "exponential"
    division_rate: float = 0.2
    gamma_shape: float = 8.0
    gamma_mean: float = 15.0
    quiescence_pressure: float = np.inf
    death_rate: float = 0.0
    death_pressure: float = np.inf
    death_slope: float = 0.0

    @classmethod
    def from_scene(cls, spec) -> "Rates":
        return cls(seed=spec.seed, min_age=spec.min_age, cycle=spec.cycle, division_rate=spec.division_rate,
                   gamma_shape=spec.gamma_shape, gamma_mean=spec.gamma_mean,
                   quiescence_pressure=spec.quiescence_pressure, death_rate=spec.death_rate,
                   death_pressure=spec.death_pressure, death_slope=spec.death_slope)

    def division_hazard(self, age) -> np.ndarray:
        """k_div(a) (1/h): 0 below a_min."""
        a = np.asarray(age, float)
        if self.cycle == "exponential":
            k = np.full_like(a, self.division_rate)
        elif self.cycle == "gamma":
            from scipy.stats import gamma
            scale = self.gamma_mean / self.gamma_shape
            s = gamma.sf(a, self.gamma_shape, scale=scale)
            k = np.where(s > 1e-300, gamma.pdf(a, self.gamma_shape, scale=scale) / np.maximum(s, 1e-300), 1e3)
        else:
            raise ValueError(f"lifecycle.cycle: expected exponential or gamma, got {self.cycle!r}")
        return np.where(a >= self.min_age, k, 0.0)

    def death_hazard(self, pressure) -> np.ndarray:
        p = np.asarray(pressure, float)
        excess = np.maximum(p - self.death_pressure, 0.0) if np.isfinite(self.death_pressure) else np.zeros_like(p)
        return self.death_rate + self.death_slope * excess

    def growth_rate(self) -> float:
        """The population growth rate r (1/h) these hazards imply without stress and
        death: the root of the Euler-Lotka equation 2 E[exp(−r τ)] = 1 over the cycle
        time τ (exponential: τ = a_min + Exp(k); gamma: τ = a_min + Gamma)."""
        from scipy.optimize import brentq
        if self.cycle == "exponential":
            def f(r):
                return 2.0 * np.exp(-r * self.min_age) * self.division_rate / (self.division_rate + r) - 1.0
        else:
            from scipy.integrate import quad
            from scipy.stats import gamma
            scale = self.gamma_mean / self.gamma_shape

            def f(r):
                # τ = a_min + the gamma time measured from a_min onwards (hazard truncated)
                s0 = gamma.sf(self.min_age, self.gamma_shape, scale=scale)
                val, _ = quad(lambda a: np.exp(-r * a) * gamma.pdf(a, self.gamma_shape, scale=scale),
                              self.min_age, np.inf)
                return 2.0 * val / s0 - 1.0
        return float(brentq(f, 1e-9, 10.0))


@dataclass
class Decisions:
    phase: np.ndarray  # new phase of every cell (GROWING or QUIESCENT for survivors)
    divide: np.ndarray  # bool per cell
    die: np.ndarray  # bool per cell


def decide(rates: Rates, ids, age, pressure, phase, step: int, dt: float) -> Decisions:
    """The decision tree of every cell for the step that just ended."""
    ids = np.asarray(ids, dtype=np.int64)
    age = np.asarray(age, float)
    p = np.asarray(pressure, float)
    phase = np.asarray(phase).copy()
    alive = phase != DEAD
    quiet = alive & (p > rates.quiescence_pressure)
    phase[alive] = np.where(quiet[alive], QUIESCENT, GROWING)
    u_die = uniform(rates.seed, ids, step, "die")
    die = alive & (u_die < 1.0 - np.exp(-rates.death_hazard(p) * dt))
    u_div = uniform(rates.seed, ids, step, "divide")
    growing = phase == GROWING
    divide = growing & ~die & (u_div < 1.0 - np.exp(-rates.division_hazard(age) * dt))
    return Decisions(phase, divide, die)


def assign_ids(next_id: int, dividing_mothers) -> tuple[dict[int, tuple[int, int]], int]:
    """Daughter ids: mothers in increasing id order get (next, next + 1), ... Returns the
    map mother → (daughter 1, daughter 2) and the new counter."""
    out = {}
    for m in sorted(int(i) for i in dividing_mothers):
        out[m] = (next_id, next_id + 1)
        next_id += 2
    return out, next_id


def principal_axes(nodes: np.ndarray, tets: np.ndarray):
    """Volume, centroid and (eigenvalues ascending, eigenvectors as columns) of the
    second moment of a tet mesh's volume about its centroid."""
    p = nodes[tets]  # (m, 4, 3)
    v = np.einsum("ij,ij->i", np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), p[:, 3] - p[:, 0]) / 6.0
    vol = float(v.sum())
    c = (v[:, None] * p.mean(axis=1)).sum(axis=0) / vol
    q = p - c
    # exact second moment of a tet: V/20 (Σ q_i q_iᵀ + (Σ q_i)(Σ q_i)ᵀ)
    s = q.sum(axis=1)
    M = (np.einsum("m,mki,mkj->ij", v, q, q) + np.einsum("m,mi,mj->ij", v, s, s)) / 20.0
    w, vecs = np.linalg.eigh(M / vol)
    return vol, c, w, vecs


def daughter_ellipsoids(nodes: np.ndarray, tets: np.ndarray, fill: float = 1.0):
    """Hertwig's rule: the cut through the centroid normal to the longest principal axis.
    Each half (the tets whose centroid lies on its side) gets the ellipsoid of its
    principal axes (a solid ellipsoid's covariance is diag(a², b², c²)/5), scaled so that
    a mesh of it holds exactly half the mother's (mesh) volume, and is placed tangent to
    the cut plane on its side. ``fill`` is the fraction of an ellipsoid's volume its
    faceted mesh holds (about 0.87 for 42 surface nodes; 1 = the analytic volume).
    Returns [(semi_axes, centre, rotation), (...)] and the cut normal."""
    if not 0.0 < fill <= 1.0:
        raise ValueError(f"fill must be in (0, 1], got {fill}")
    vol, c, w, vecs = principal_axes(nodes, tets)
    n = vecs[:, -1]  # the longest axis
    cen = nodes[tets].mean(axis=1)
    side = (cen - c) @ n > 0.0
    out = []
    for s, sign in ((~side, -1.0), (side, 1.0)):
        _, ch, wh, vh = principal_axes(nodes, tets[s])
        axes = np.sqrt(5.0 * np.maximum(wh, 1e-300))
        axes *= (0.5 * vol / (fill * 4.0 / 3.0 * np.pi * np.prod(axes))) ** (1.0 / 3.0)
        if np.linalg.det(vh) < 0:
            vh = vh.copy()
            vh[:, 0] = -vh[:, 0]
        # extent of the ellipsoid along n (support function), so that it just touches the plane
        A = vh @ np.diag(axes) @ vh.T
        h = float(np.linalg.norm(A @ n))
        centre = c + sign * h * n + (ch - c - ((ch - c) @ n) * n)  # lateral offset of the half kept
        out.append((tuple(axes), centre, vh))
    return out, n

