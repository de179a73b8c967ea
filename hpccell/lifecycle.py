"""The life cycle of a cell (docs/model.md §5): growing, quiescent, dividing, dead — pure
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

from dataclasses import dataclass, fields

import numpy as np

from hpccell.cells import DEAD, DIVIDING, GROWING, QUIESCENT  # noqa: F401 - the phases, named here too
from hpccell.scene import Lifecycle

#: the scene's defaults: Rates is the part of ``[lifecycle]`` the hazards read
_SPEC = Lifecycle()
PURPOSE = {"divide": 1, "die": 2, "initial_age": 3, "division_axis": 4, "division_frame": 5}
#: principal variances of a mother (or a daughter half) whose relative difference
#: (to the largest) is below this count as equal (``lifecycle.axis_tolerance``'s default):
#: the axis or frame inside their eigenspace is then drawn from the keyed stream instead
#: of being left to round-off
AXIS_TOLERANCE = 0.01


def _mix(z: np.ndarray) -> np.ndarray:
    """SplitMix64's finaliser (a bijective 64-bit mix; uint64 arithmetic wraps)."""
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


def _hash(seed: int, cell_ids, step: int, purpose: str) -> np.ndarray:
    """SplitMix64 rounds chained over seed, purpose, id and step: one uint64 per id."""
    ids = np.asarray(cell_ids, dtype=np.int64).ravel().astype(np.uint64)
    with np.errstate(over="ignore"):
        h = _mix(np.full(len(ids), np.uint64(seed) + np.uint64(0x9E3779B97F4A7C15), dtype=np.uint64))
        h = _mix(h ^ np.uint64(PURPOSE[purpose]))
        h = _mix(h ^ ids)
        return _mix(h ^ np.uint64(step))


def uniform(seed: int, cell_ids, step: int, purpose: str) -> np.ndarray:
    """One U[0, 1) number per cell id for (seed, id, step, purpose); order-independent.

    A counter-based generator: the number is a hash of the four integers (SplitMix64
    rounds chained over seed, purpose, id and step), vectorised over the ids, so it costs
    the same for one cell or 10⁵ and needs no state to save or restore."""
    h = _hash(seed, cell_ids, step, purpose)
    return (h >> np.uint64(11)).astype(np.float64) * (1.0 / 9007199254740992.0)


def uniforms(seed: int, cell_id: int, step: int, purpose: str, n: int) -> np.ndarray:
    """n numbers in (0, 1) for one (seed, id, step, purpose): its hash continued by a
    counter (one more SplitMix64 round per number)."""
    h0 = _hash(seed, [cell_id], step, purpose)[0]
    with np.errstate(over="ignore"):
        h = _mix(h0 ^ (np.arange(1, n + 1, dtype=np.uint64) * np.uint64(0xD1B54A32D192ED03)))
    return ((h >> np.uint64(11)).astype(np.float64) + 0.5) * (1.0 / 9007199254740992.0)


def keyed_normals(seed: int, cell_id: int, step: int, purpose: str, shape) -> np.ndarray:
    """Standard normal numbers of the given shape for one (seed, id, step, purpose)
    (Box-Muller on :func:`uniforms`): the same on every rank and after a restart."""
    n = int(np.prod(shape))
    u = uniforms(seed, cell_id, step, purpose, 2 * ((n + 1) // 2)).reshape(2, -1)
    r = np.sqrt(-2.0 * np.log(u[0]))
    z = np.concatenate([r * np.cos(2.0 * np.pi * u[1]), r * np.sin(2.0 * np.pi * u[1])])
    return z[:n].reshape(shape)


@dataclass(frozen=True)
class Rates:
    """The hazards' parameters: the part of the scene's ``[lifecycle]`` (hpccell.scene.Lifecycle,
    whose defaults these are) that the division and death rules read; hours and kPa."""
    seed: int = _SPEC.seed
    min_age: float = _SPEC.min_age
    cycle: str = _SPEC.cycle
    division_rate: float = _SPEC.division_rate
    gamma_shape: float = _SPEC.gamma_shape
    gamma_mean: float = _SPEC.gamma_mean
    quiescence_pressure: float = _SPEC.quiescence_pressure
    death_rate: float = _SPEC.death_rate
    death_pressure: float = _SPEC.death_pressure
    death_slope: float = _SPEC.death_slope

    @classmethod
    def from_scene(cls, spec: Lifecycle) -> "Rates":
        return cls(**{f.name: getattr(spec, f.name) for f in fields(cls)})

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
        time τ (exponential: τ = a_min + Exp(k); gamma: τ = a_min + Gamma). 0 when the
        cells never divide (cycle = exponential with division_rate = 0)."""
        from scipy.optimize import brentq
        if self.cycle == "exponential" and self.division_rate <= 0.0:
            return 0.0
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


def eigen_groups(w: np.ndarray, tol: float) -> list[np.ndarray]:
    """Indices of ascending eigenvalues w grouped where neighbours differ by at most
    ``tol`` of the largest |w| (a chain: a, b, c with small gaps is one group)."""
    scale = max(float(np.abs(w).max()), 1e-300)
    groups, cur = [], [0]
    for i in range(1, len(w)):
        if w[i] - w[i - 1] <= tol * scale:
            cur.append(i)
        else:
            groups.append(np.array(cur))
            cur = [i]
    groups.append(np.array(cur))
    return groups


def stable_frame(w: np.ndarray, vecs: np.ndarray, reference: np.ndarray, tol: float) -> np.ndarray:
    """A right-handed orthonormal eigenframe (columns in the order of the ascending w)
    that round-off cannot flip: inside every group of equal eigenvalues (within ``tol``,
    :func:`eigen_groups`) the columns are the group's projector applied to the next
    columns of ``reference`` (3×3, e.g. a keyed random matrix), orthonormalised in order;
    a single eigenvector gets the sign of its reference column. The projector of a group
    is stable under perturbations small against the gaps to the other groups, while the
    eigenvectors eigh returns inside a group are not (nor their signs)."""
    out = np.empty((3, 3))
    k = 0
    for g in eigen_groups(w, tol):
        P = vecs[:, g] @ vecs[:, g].T
        done = []
        for i in g:
            u = P @ reference[:, k]
            k += 1
            for d in done:
                u = u - (d @ u) * d
            u = u / np.linalg.norm(u)
            done.append(u)
            out[:, i] = u
    if np.linalg.det(out) < 0:
        out[:, 0] = -out[:, 0]
    return out


def division_axis(w: np.ndarray, vecs: np.ndarray, z: np.ndarray, tol: float = AXIS_TOLERANCE) -> np.ndarray:
    """The unit normal of the cut (Hertwig's rule): the longest principal axis, signed by
    the keyed vector z (n·z > 0); where the largest principal variances are equal within
    ``tol`` (relative), the direction inside their eigenspace is z projected onto it,
    uniform there for a standard normal z (a round cell divides along a random axis)."""
    g = eigen_groups(w, tol)[-1]
    P = vecs[:, g] @ vecs[:, g].T
    n = P @ z
    return n / np.linalg.norm(n)


def daughter_ellipsoids(nodes: np.ndarray, tets: np.ndarray, fill: float = 1.0, key: tuple | None = None,
                        tol: float = AXIS_TOLERANCE):
    """Hertwig's rule: the cut through the centroid normal to the longest principal axis.
    Each half (the tets whose centroid lies on its side) gets the ellipsoid of its
    principal axes (a solid ellipsoid's covariance is diag(a², b², c²)/5), scaled so that
    a mesh of it holds exactly half the mother's (mesh) volume, and is placed tangent to
    the cut plane on its side. ``fill`` is the fraction of an ellipsoid's volume its
    faceted mesh holds (about 0.87 for 42 surface nodes; 1 = the analytic volume).

    ``key`` = (seed, mother id, tick) makes every choice that round-off could flip a
    keyed one (the same on every rank count and after a restart): the cut normal's sign,
    its direction inside a degenerate eigenspace of the largest principal variances
    (within ``tol``), and the daughters' frames (a hemisphere of a round cell has two
    equal lateral axes; its mesh's orientation about them); tets whose centroid lies on
    the plane (to 1e-9 of the mother's size) go by a second keyed direction. Without a
    key a fixed reference is used (deterministic, not random).
    Returns [(semi_axes, centre, rotation), (...)] and the cut normal."""
    if not 0.0 < fill <= 1.0:
        raise ValueError(f"fill must be in (0, 1], got {fill}")
    if key is not None:
        seed, cid, tick = (int(v) for v in key)
        z = keyed_normals(seed, cid, tick, "division_axis", (2, 3))
        frames = keyed_normals(seed, cid, tick, "division_frame", (2, 3, 3))
    else:
        z = np.array([[0.5773502691896258, 0.5773502691896258, 0.5773502691896258], [1.0, -0.5, 0.25]])
        frames = np.stack([np.array([[1.0, 0.3, 0.1], [0.2, 1.0, 0.4], [0.15, 0.25, 1.0]])] * 2)
    vol, c, w, vecs = principal_axes(nodes, tets)
    n = division_axis(w, vecs, z[0], tol)
    cen = nodes[tets].mean(axis=1)
    s = (cen - c) @ n
    size = float(np.sqrt(max(w.max(), 1e-300)))
    tie = np.abs(s) <= 1e-9 * size
    side = np.where(tie, (cen - c) @ z[1] > 0.0, s > 0.0)
    out = []
    for k, (half, sign) in enumerate(((~side, -1.0), (side, 1.0))):
        _, ch, wh, vh = principal_axes(nodes, tets[half])
        vh = stable_frame(wh, vh, frames[k], tol)
        axes = np.sqrt(5.0 * np.maximum(wh, 1e-300))
        axes *= (0.5 * vol / (fill * 4.0 / 3.0 * np.pi * np.prod(axes))) ** (1.0 / 3.0)
        # extent of the ellipsoid along n (support function), so that it just touches the plane
        A = vh @ np.diag(axes) @ vh.T
        h = float(np.linalg.norm(A @ n))
        centre = c + sign * h * n + (ch - c - ((ch - c) @ n) * n)  # lateral offset of the half kept
        out.append((tuple(axes), centre, vh))
    return out, n
