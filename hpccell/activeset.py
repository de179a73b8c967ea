"""The frozen contact formulation's set control (``contact.formulation = "frozen"``): each
solve uses the active contact set frozen at its start, and a converged solution counts
only when the set found afresh at it is the same, or differs by forces within the
tolerances; otherwise the run refreshes its lists and solves again. The smooth
formulation (the cluster scenes' default) needs none of this."""
from __future__ import annotations

import hashlib

import numpy as np
from mpi4py import MPI


class FrozenSets:
    """The set control of one cluster run (``run``: a ClusterRun, whose lists, contact
    terms, halo exchange and problem it uses), and its counts: ``resolves`` (solves
    repeated for a changed set), ``accepted`` (solutions whose changed set moved no force
    by more than the tolerance), of those ``cycle_accepted`` (accepted only because the
    sets cycle, or the re-solves ran out, within ``contact.cycle_rtol``: not equilibria to
    the set tolerance) and ``cycle_gap_max``, the largest force gap so accepted (nN)."""

    def __init__(self, run):
        self.run = run
        self.resolves = 0
        self.accepted = 0
        self.cycle_accepted = 0
        self.cycle_gap_max = 0.0
        self._seen: set = set()
        self._checks = 0

    def new_step(self) -> None:
        """Forget the sets seen: a new step starts."""
        self._seen = set()
        self._checks = 0  # solutions checked this step

    def freeze(self, xe: np.ndarray) -> None:
        for t in self.run.contacts:
            t.freeze(xe, self.run.freeze_margin)

    def key(self, xe: np.ndarray) -> bytes:
        """Collective. A digest of the contact set found at xe over all ranks, in global
        names (cell ids, node and triangle numbers within their cells, feature), so that
        a set seen before in a step is recognised after list rebuilds too; every rank's
        digest in rank order (a rank whose own part did not change must not report a
        repeat)."""
        h = hashlib.sha1()
        for t in self.run.contacts:
            an, at, af = t._find(xe)[:3]
            if len(an):
                h.update(t.pair_ids.tobytes())
                h.update(np.ascontiguousarray(t.slave_names[an]).tobytes())
                h.update(np.ascontiguousarray(at).tobytes())
                h.update(np.ascontiguousarray(af).tobytes())
        return hashlib.sha1(b"".join(self.run.layout.mpi.allgather(h.digest()))).digest()

    def accept(self, x_new: np.ndarray) -> bool:
        """Collective. Does the converged solve at x_new count? Its nodes must have stayed
        within the skin and its active set be the one it was solved with. A set seen
        before in this step (the re-solves cycle, e.g. a node flipping between two
        features of a coarse surface: no set is consistent at this resolution) is
        accepted when the forces of the fresh and the frozen set differ by at most
        ``contact.cycle_rtol`` of the largest, also when a node left the skin (the next
        step's search then starts from the accepted positions); so is the solution of the
        step's last allowed re-solve (``max_resolves``) within the same bound: the set
        does not settle at this resolution, and cutting the step would not change that.
        Otherwise the lists are refreshed (or the set refrozen) for a re-solve."""
        run = self.run
        mpi = run.layout.mpi
        c = run.scene.contact
        last = self._checks >= c.max_resolves  # the step's contact re-solves are spent
        self._checks += 1
        if mpi.allreduce(int(run._needs_rebuild(x_new)) if run.n_cells_total > 1 else 0, op=MPI.MAX):
            xe = run.ext_positions(x_new)
            if mpi.allreduce(int(any([t.active_set_changed(xe) for t in run.contacts])), op=MPI.MAX):
                key = self.key(xe)
                if key in self._seen or last:
                    gap, f_max = self.residual(xe)
                    if gap <= c.cycle_rtol * f_max:
                        self._count(gap, cycling=True)
                        return True
                self._seen.add(key)
            elif last:  # the same set, only a node beyond the skin: the next step searches
                return True
            run._refresh(x_new, force=True)
            self.freeze(run.ext_positions(x_new))
            return False
        xe = run.ext_positions(x_new)
        changed = any([t.active_set_changed(xe) for t in run.contacts])
        if mpi.allreduce(int(changed), op=MPI.MAX):
            gap, f_max = self.residual(xe)
            key = self.key(xe)
            cycling = key in self._seen or last
            self._seen.add(key)
            within = gap <= max(c.set_tolerance, c.set_rtol * f_max)
            if within or (cycling and gap <= c.cycle_rtol * f_max):
                self._count(gap, cycling=not within)
                return True
            self.resolves += 1
            self.freeze(xe)
            return False
        return True

    def _count(self, gap: float, cycling: bool) -> None:
        self.accepted += 1
        if cycling:
            self.cycle_accepted += 1
            self.cycle_gap_max = max(self.cycle_gap_max, gap)

    def residual(self, xe: np.ndarray) -> tuple[float, float]:
        """Collective. (largest nodal force by which the contact forces on the active set
        found afresh at xe differ from those of the frozen set the solve used, i.e. the
        residual of the unfrozen problem at a solution of the frozen one; largest nodal
        contact force on the fresh set), both in nN."""
        run = self.run
        r = np.zeros_like(xe)
        r_new = np.zeros_like(xe)
        for t in run.contacts:
            t.add_residual(xe, r)  # frozen set
            t.frozen = False
            try:
                t.add_residual(xe, r_new)
            finally:
                t.frozen = True
        n_own = run.store.n_nodes
        out = []
        for v in (r - r_new, r_new):
            if run.exchange is not None:
                own = np.empty(3 * n_own)
                run.exchange.reverse(v, own)
                own = own.reshape(-1, 3)
            else:
                own = v[:n_own].copy()
            own.reshape(-1)[run.problem.fixed_dofs] = 0.0
            out.append(float(np.linalg.norm(own, axis=1).max()) if own.size else 0.0)
        mpi = run.layout.mpi
        return float(mpi.allreduce(out[0], op=MPI.MAX)), float(mpi.allreduce(out[1], op=MPI.MAX))
