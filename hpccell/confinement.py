"""The growing cluster's confinement: a rigid spherical shell (``confinement.shell_radius``)
or the external pressure's soft shell (``confinement.pressure``), whose radius a servo
controller moves so that its mean radial stress on the cells follows the target
pressure. The controller is its own object with its own checkpoint state; the run calls
it around each trial step (:meth:`ServoShell.predict`, :meth:`ServoShell.correct`,
:meth:`ServoShell.save` / :meth:`ServoShell.restore`)."""
from __future__ import annotations

import numpy as np
from mpi4py import MPI

#: the servo shell's radius before the external pressure starts (no node reaches it)
OFF = 1e30
#: shell radius corrections per step at most (then the step is accepted as it is)
MAX_SHELL_CORRECTIONS = 4


def _sum(comm, a) -> np.ndarray:
    """Collective. The element-wise sum of a float array over the ranks."""
    a = np.ascontiguousarray(a, dtype=np.float64)
    out = np.empty_like(a)
    comm.Allreduce(a, out, op=MPI.SUM)
    return out


def surface_extent(comm, x: np.ndarray, surf: np.ndarray, centre: np.ndarray) -> float:
    """Collective. The largest distance of a surface node from centre (µm)."""
    r = float(np.linalg.norm(x[surf] - centre, axis=1).max()) if len(surf) else 0.0
    return float(comm.allreduce(r, op=MPI.MAX))


def shell_pressure(comm, shell, x: np.ndarray) -> float:
    """Collective. Mean radial stress of a shell on the cells (kPa; 0 without one or
    before it is on) at positions x: its force F over the area of the sphere the cells
    touch it on, of radius d̄ = Σ f_a d_a / F (the force-weighted distance of the touching
    nodes from the centre). With d̄ the virial reads Σ_c p_c V_c ≈ F d̄ / 3 = p (4/3)π d̄³;
    the shell's own radius R would overstate the pressure when the cells sink into it."""
    fd = shell.moments(x) if shell is not None and shell.radius < OFF else (0.0, 0.0)
    F, Fd = _sum(comm, np.array(fd))
    if F <= 0.0:
        return 0.0
    d = Fd / F
    return float(F / (4.0 * np.pi * d * d))


class ServoShell:
    """The external pressure's soft shell and its controller (``[confinement]``).

    State (checkpointed, :meth:`state`): the radius (OFF until the pressure starts), the
    centre and the rows ``(time, target kPa, shell kPa, radius µm, corrections)`` of the
    accepted steps. Per trial step: :meth:`predict` sets the target and moves the shell
    with the growth of the cells' stress-free volume; after each converged solve
    :meth:`correct` accepts it (within ``confinement.tolerance``, or out of corrections)
    or moves the shell and asks for a re-solve; a rejected step puts it back
    (:meth:`save`, :meth:`restore`)."""

    def __init__(self, spec, comm, max_step: float, state: dict | None = None):
        self.spec = spec
        self.comm = comm
        self.max_step = float(max_step)  # the largest correction of the radius (µm)
        self.radius, self.centre = OFF, np.zeros(3)
        self.rows: list[tuple] = []
        if state:
            self.radius = float(state["radius"])
            self.centre = np.asarray(state["centre"], float)
            self.rows = [tuple(r) for r in state["rows"]]
        self.target, self.corrections, self._tries = 0.0, 0, []
        self.term = None  # the Shell term of the current build (attach)

    def state(self) -> dict:
        """What a checkpoint stores."""
        return {"radius": self.radius, "centre": self.centre.tolist(), "rows": [list(r) for r in self.rows]}

    def attach(self, surf: np.ndarray, areas: np.ndarray):
        """The Shell term on the own surface nodes (a rebuild makes a new one): stiffness
        pressure / depth, at the controller's radius and centre."""
        from hpccell.physics.shell import Shell
        c = self.spec
        self.term = Shell(surf, areas, self.centre, self.radius, c.pressure / c.depth)
        return self.term

    def pressure_target(self, t: float) -> float:
        """The external pressure at time t (kPa): 0 before ``confinement.start``, then a
        linear ramp over ``confinement.ramp`` hours to ``confinement.pressure``."""
        c = self.spec
        if c.pressure <= 0 or t <= c.start + 1e-12:
            return 0.0
        return c.pressure * (min(1.0, (t - c.start) / c.ramp) if c.ramp > 0 else 1.0)

    def _set_radius(self, R: float) -> None:
        self.radius = float(R)
        self.term.radius = float(R)

    def predict(self, t: float, x: np.ndarray, surf: np.ndarray, grown_ratio) -> None:
        """Collective. Before a trial step to t: switch the shell on when the pressure
        starts (centred on the cluster, touching its outermost node), else move it with
        the cube root of ``grown_ratio()``, the growth of the cells' stress-free volume
        over the step."""
        self.target = P = self.pressure_target(t)
        self._tries = []
        self.corrections = 0
        if P <= 0:
            return
        if self.radius >= OFF:
            tot = _sum(self.comm, np.append(x[surf].sum(axis=0), len(surf)))
            self.centre = tot[:3] / max(tot[3], 1.0)
            self.term.centre = self.centre
            self._set_radius(surface_extent(self.comm, x, surf, self.centre))
            return
        self._set_radius(self.radius * grown_ratio() ** (1.0 / 3.0))

    def correct(self, x: np.ndarray, surf: np.ndarray) -> bool:
        """Collective. After a converged solve: True if the shell's pressure is within
        ``confinement.tolerance`` of the target (or the corrections are used up); else
        move the shell (a secant step on p(R), the first from the rigid-cell slope
        dp/dR ≈ −κ A_touching / (4πR²), at most ``max_step``) and ask for a re-solve."""
        P = self.target
        if P <= 0:
            return True
        c = self.spec
        p = shell_pressure(self.comm, self.term, x)
        R = self.radius
        if abs(p - P) <= c.tolerance * P or self.corrections >= MAX_SHELL_CORRECTIONS:
            return True
        self.corrections += 1
        tries = self._tries
        tries.append((R, p))
        if p <= 0.0:  # nothing touches: bring the shell to the outermost node
            R_new = surface_extent(self.comm, x, surf, self.centre) - 0.25 * c.depth * P / c.pressure
        elif len(tries) >= 2 and abs(tries[-1][1] - tries[-2][1]) > 1e-12 * P:
            (R0, p0), (R1, p1) = tries[-2], tries[-1]
            R_new = R1 + (P - p1) * (R1 - R0) / (p1 - p0)
        else:
            touching = self.term.penetration(x) > 0
            a = float(self.comm.allreduce(float(self.term.areas[touching].sum())))
            slope = -self.term.kappa * a / (4.0 * np.pi * R * R)
            R_new = R + (P - p) / slope
        self._set_radius(float(np.clip(R_new, R - self.max_step, R + self.max_step)))
        return False

    def save(self) -> tuple:
        return self.radius, self.centre.copy()

    def restore(self, saved: tuple) -> None:
        """After a rejected step: the shell where it was before it."""
        self.centre = saved[1]
        self.term.centre = saved[1]
        self._set_radius(saved[0])

    def record(self, t: float, p_shell: float) -> None:
        """An accepted step's row."""
        self.rows.append((t, self.target, p_shell, self.radius if self.radius < OFF else 0.0, self.corrections))
