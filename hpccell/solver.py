"""The nonlinear solver: one global PETSc SNES on the node positions.

Newton with a backtracking line search on the *energy* (SNESSetObjective): a trial step
that raises the total potential, or leaves the domain (J <= 0 gives energy +inf), is cut
back. A residual evaluated outside the domain is reported with SNESSetFunctionDomainError
on every rank (the flag is reduced first, so all ranks stop together).

All knobs come from the PETSc options database under the solver's options prefix
(``prefix`` argument, empty for the CLI's solver): ``-snes_*``, ``-ksp_*``, ``-pc_*``.
Defaults (set before ``setFromOptions``, so options override them) are those chosen by
``scripts/bench_solvers.py`` and documented in docs/solvers.md.
"""
from __future__ import annotations

import atexit
import weakref
from dataclasses import dataclass

import numpy as np
from mpi4py import MPI


from hpccell.descent import DescentGuard
from hpccell.linsys import AssembledSystem, CellView, TwoLevelSystem, wants_assembled
from hpccell.petsc import (OWN_OPTIONS, PETSc, Layout, OptionDefaults, event, get_lag_preconditioner,
                           set_function_domain_error, set_lag_preconditioner, snes_converged_default)
from hpccell.problem import Problem

_MPI_MAX = MPI.MAX


@dataclass
class SolveResult:
    converged: bool
    reason: str
    newton_its: int
    linear_its: int
    domain_error: bool
    residual_norm: float
    #: stopped because the watched state went stale (:meth:`NonlinearSolver.watch`); the
    #: iterate it reached was written back, and the solve goes on from it
    stale: bool = False


#: default absolute residual tolerance (nN). The energy is resolved to about 1e-16
#: relative; below a residual of ~sqrt(2 λ_max ε E), 1e-6-1e-5 nN on the compression
#: meshes, the line search cannot rank trial points any more (they differ by less than
#: the energy's round-off), see docs/solvers.md.
ATOL = 1e-5
#: a line search that stalled because every trial energy equalled the current one to
#: round-off (|ΔE| <= FLOOR_RTOL |E|) counts as converged if the residual is below
#: FLOOR_FACTOR times the absolute tolerance
FLOOR_RTOL = 1e-12
#: the loosest linear tolerance Eisenstat-Walker may set (the two-level solver)
EW_RTOL_MAX = 1e-2
#: below EW_FINISH times the absolute tolerance, Eisenstat-Walker hands over to the
#: fixed tolerance, so that the last Newton steps are exact ones
EW_FINISH = 1e3
FLOOR_FACTOR = 1e3

_REASONS = {v: k for k, v in vars(PETSc.SNES.ConvergedReason).items() if isinstance(v, int)}

#: the two-level preconditioner's set-up every PC_LAG-th Newton iteration
#: (-snes_lag_preconditioner overrides)
PC_LAG = 1

#: solvers not yet destroyed: their PETSc objects hold Python contexts (the two-level
#: solver's KSP and PC), which PETSc's own finalisation, after the interpreter is gone,
#: must not reach (a segmentation fault); they are destroyed at the interpreter's exit
_LIVE: "weakref.WeakSet[NonlinearSolver]" = weakref.WeakSet()


@atexit.register
def _destroy_live() -> None:
    """Collective (every rank runs it at a normal exit): the live solvers, then the PETSc
    objects whose Python handles were collected (petsc4py defers their destruction)."""
    for s in list(_LIVE):
        s.destroy()
    if hasattr(PETSc, "garbage_cleanup"):
        # every rank enters the clean-up's collectives with a list of its own: PETSc skips
        # them on a rank without deferred garbage on the communicator, and the others wait
        # for it forever. A small vector dropped on every rank gives each one (its inner
        # communicator is held on every rank, petsc.hold_communicator: no duplication)
        if PETSc.COMM_WORLD.getSize() > 1:
            v = PETSc.Vec().createMPI(1, comm=PETSc.COMM_WORLD)
            del v
        PETSc.garbage_cleanup()


class EisenstatWalker:
    """Inexact Newton for the two-level solver: the linear tolerance of each Newton
    iteration follows the residual (``-newton_ksp_ew``, on by default; at most
    EW_RTOL_MAX; exact from ``-newton_ksp_ew_finish`` on). PETSc's own -snes_ksp_ew is
    attached at SNES set-up to a KSP that a pattern rebuild replaces, hence this one."""

    def __init__(self, rtol_max: float, finish: float):
        self.rtol_max, self.finish = float(rtol_max), float(finish)
        self.last = (np.nan, np.nan)  # (‖F‖, η) of the last Newton iteration

    def set_tolerance(self, snes) -> None:
        """Eisenstat-Walker's choice 2 (PETSc's defaults): η₀ = 0.3, then
        η_k = (‖F_k‖/‖F_k−1‖)^α, α = (1 + √5)/2, kept ≥ η_k−1^α when that exceeds 0.1,
        at most ``rtol_max`` and at least cellpc.LINEAR_RTOL, which it is once
        ‖F‖ ≤ ``finish`` times the absolute tolerance; set on the SNES's KSP. The norms
        are global reductions, so every rank sets the same tolerance."""
        from hpccell.cellpc import LINEAR_RTOL
        fnorm = float(snes.getFunctionNorm())
        its = snes.getIterationNumber()
        prev_f, prev_eta = self.last
        alpha = 0.5 * (1.0 + np.sqrt(5.0))
        if its == 0 or not np.isfinite(prev_f) or prev_f <= 0.0:
            eta = self.rtol_max
        else:
            eta = (fnorm / prev_f) ** alpha
            guard = prev_eta ** alpha
            if guard > 0.1:
                eta = max(eta, guard)
            eta = min(eta, self.rtol_max)
        eta = max(eta, LINEAR_RTOL)
        if fnorm <= self.finish * snes.getTolerances()[1]:
            eta = LINEAR_RTOL
        self.last = (fnorm, eta)
        snes.getKSP().setTolerances(rtol=eta)


class NonlinearSolver:
    """Owns the SNES, its KSP/PC and the Newton system (:mod:`hpccell.linsys`);
    ``problem`` supplies local physics.

    Collective (construction and :meth:`solve`).
    """

    def __init__(self, problem: Problem, layout: Layout, prefix: str = "", near_null_space: bool = True,
                 exchange=None, max_step: float = np.inf, cells: np.ndarray | None = None,
                 held_cells: np.ndarray | None = None, view: CellView | None = None):
        """``cells``: the own cells' node ranges (``node_ptr``, own-node numbering) of a
        problem made of cells; it makes the two-level cell-block preconditioner with
        truncated CG the default linear solver (:mod:`hpccell.cellpc`), on the cells of
        ``view`` (the own cells alone by default). ``held_cells``: a mask of those whose
        DOFs are all prescribed (:class:`hpccell.cellpc.CellLayout`)."""
        self.problem = problem
        self.layout = layout
        self.exchange = exchange  # hpccell.halo.GhostExchange when the problem has ghost nodes
        self.mpi = layout.mpi
        self.prefix = prefix
        self.defaults = OptionDefaults()  # the option defaults it put into the database
        self._destroyed = False
        _LIVE.add(self)
        opts = PETSc.Options(prefix)
        self._init_modes(opts, cells is not None)
        self.x = layout.create_vec()
        self.r = layout.create_vec()
        self._x_loc = np.empty((problem.n_nodes, 3))
        self._r_loc = np.empty((problem.n_nodes, 3))
        self._domain_error = False
        self._energy_cache = None
        self.system = self._make_system(cells, held_cells, view)
        self.cells = getattr(self.system, "cells", None)
        self._init_snes(opts, near_null_space)
        # the line search's precheck: a descent direction of bounded length (hpccell/descent.py)
        self.guard = DescentGuard(self, max_step)

    @property
    def n_shifted(self) -> int:
        """Newton directions replaced by a shifted solve so far."""
        return self.guard.n_shifted

    @property
    def A(self) -> PETSc.Mat:
        """The Newton matrix SNES holds (a shell for the two-level system)."""
        return self.system.J

    def _init_modes(self, opts, of_cells: bool) -> None:
        """The Newton matrix (the exact tangent, or its element-wise positive
        semi-definite projection: -newton_tangent) and the preconditioner's
        (-newton_pc_tangent; projected by default for the two-level solver)."""
        self.tangent_mode = opts.getString("newton_tangent", "exact")
        self._pc_tangent_set = opts.hasName("newton_pc_tangent")
        self.pc_tangent = opts.getString("newton_pc_tangent", "projected" if of_cells else "exact")
        for key, v in (("newton_tangent", self.tangent_mode), ("newton_pc_tangent", self.pc_tangent)):
            if v not in OWN_OPTIONS[key]:
                raise ValueError(f"-{self.prefix}{key}: expected exact or projected, got {v!r}")

    def _make_system(self, cells, held_cells, view):
        """Collective. The two-level system for a problem of cells whose blocks fit and
        whose options choose no other solver, else the assembled one."""
        from hpccell import cellpc
        if cells is not None:
            largest = int(np.diff(cells).max()) if len(cells) > 1 else 0
            if 3 * self.mpi.allreduce(largest, op=_MPI_MAX) > cellpc.MAX_BLOCK or wants_assembled(self.prefix):
                cells = None  # fine cells (dense blocks would not fit), or a solver by option
        if cells is None:
            if not self._pc_tangent_set:
                self.pc_tangent = self.tangent_mode
            return AssembledSystem(self)
        if view is None:
            st = self.layout
            view = CellView.own(np.arange(len(cells) - 1), cells, self.mpi.rank, st.start)
        return TwoLevelSystem(self, cells, held_cells, view)

    def _init_snes(self, opts, near_null_space: bool) -> None:
        """Collective. SNES (newtonls, backtracking on the energy, the descent precheck),
        its linear solver, Eisenstat-Walker, the preconditioner lag, the options."""
        layout, prefix = self.layout, self.prefix
        self.snes = PETSc.SNES().create(comm=layout.petsc_comm)
        self.snes.setOptionsPrefix(prefix)
        self.snes.setType("newtonls")
        self.snes.setTolerances(rtol=1e-10, atol=ATOL, stol=1e-12, max_it=40)
        self.snes.setObjective(self._objective)
        self.snes.setFunction(self._function, self.r)
        self.snes.setJacobian(self._jacobian, self.system.J, self.system.P)
        # backtracking on the objective (energy); newtonls' default, made explicit
        if hasattr(self.snes, "getLineSearch"):  # petsc4py >= 3.19
            self.snes.getLineSearch().setType("bt")
        else:
            self.defaults.set(prefix, {"snes_linesearch_type": "bt"})
        self.system.configure(self.snes.getKSP())
        two_level = self.system.kind == "two-level"
        # inexact Newton for the two-level solver (-newton_ksp_ew, on by default): the
        # linear tolerance follows the residual (Eisenstat-Walker, set per Newton
        # iteration in _jacobian), and the last steps, below EW_FINISH times the absolute
        # tolerance, are exact ones at cellpc.LINEAR_RTOL, so that rank counts end on the
        # same converged state to round-off
        self.ew = EisenstatWalker(EW_RTOL_MAX, opts.getReal("newton_ksp_ew_finish", EW_FINISH)) \
            if two_level and opts.getBool("newton_ksp_ew", True) else None
        # the preconditioner rebuilt at every PC_LAG-th Newton iteration of a solve
        # (PETSc's -snes_lag_preconditioner, which overrides it)
        if two_level:
            set_lag_preconditioner(self.snes, PC_LAG)
        self.pc_setups = 0
        self._near_null = near_null_space
        self.snes.setLineSearchPreCheck(self._precheck)  # DescentGuard.precheck, made in __init__
        self.snes.setFromOptions()
        if not two_level and self.system.Pm is not None and not self._pc_tangent_set \
                and self.snes.getKSP().getType() != PETSc.KSP.Type.PYTHON:
            self.system.drop_preconditioner_matrix()
            self.pc_tangent = self.tangent_mode
            self.snes.setJacobian(self._jacobian, self.system.J, self.system.J)
        self._line_energies: list[float] = []

    def linear_stats(self) -> dict:
        """Counts of the Krylov solver's exits and the cell blocks clamped (two-level
        solver only; empty otherwise)."""
        return self.system.stats()

    # -- callbacks (collective) -------------------------------------------------------
    def _local(self, X: PETSc.Vec) -> np.ndarray:
        """Own and ghost positions (n_nodes, 3) at X (collective with ghosts)."""
        if self.exchange is not None:
            self._x_loc[:] = self.exchange.forward(X.getArray(readonly=True))
        else:
            self._x_loc.reshape(-1)[:] = X.getArray(readonly=True)
        return self._x_loc

    def _objective(self, snes, X) -> float:
        """Collective. The energy at X. The line search asks for it at every iteration's
        start, which is the last iteration's accepted trial point: this rank's part is
        kept with its positions and reused when they are the same (within a solve)."""
        x = self._local(X)
        last = self._energy_cache
        if last is not None and np.array_equal(last[0], x):
            e = last[1]
        else:
            with _Event("Energy"):
                e = self.problem.energy(x)
            self._energy_cache = (x.copy(), e)
        e = float(self.mpi.allreduce(e if np.isfinite(e) else np.inf))
        self._line_energies.append(e)
        return e

    def _function(self, snes, X, F) -> None:
        with _Event("Residual"):
            x = self._local(X)
            if self.exchange is not None:  # ghost rows go to their owners
                ok = self.problem.residual(x, self._r_loc)
                self.exchange.reverse(self._r_loc, F.getArray())
            else:
                ok = self.problem.residual(x, F.getArray().reshape(-1, 3))
        bad = self.mpi.allreduce(0 if ok else 1)
        self._domain_error = bad > 0
        if bad:
            F.getArray()[:] = 0.0
            set_function_domain_error(snes)

    def _jacobian(self, snes, X, J, P) -> None:
        lagged = False
        if self.system.kind == "two-level":
            # a lagged iteration keeps the last preconditioner (cell blocks, coarse space
            # and its factorisation: additive, B⁻¹ + Q A_c⁻¹ Qᵀ stays SPD whatever the lag)
            lag = get_lag_preconditioner(snes)
            lagged = self.pc_setups > 0 and (lag == -1 or (lag > 1 and snes.getIterationNumber() % lag != 0))
        with _Event("Assembly"):
            x = self._local(X)
            self.system.fill(x, X.getArray(readonly=True).reshape(-1, 3), lagged)
        if not lagged and self.system.kind == "two-level":
            self.pc_setups += 1
        if self.ew is not None:
            self.ew.set_tolerance(snes)

    def _precheck(self, X, Y, *args) -> bool:
        self._line_energies = []  # the line search that follows evaluates E(X), then trials
        return self.guard.precheck(Y)

    def reset_pattern(self, exchange=None, view: CellView | None = None) -> None:
        """Collective. After the problem's terms changed (a list rebuild): the ghost
        exchange that goes with its ghost nodes, when they changed, and the cells' view
        (two-level); an assembled system makes matrices for the new structure."""
        if exchange is not None:
            self.exchange = exchange
        self._x_loc = np.empty((self.problem.n_nodes, 3))
        self._r_loc = np.empty((self.problem.n_nodes, 3))
        if self.system.kind == "two-level":
            if view is not None:
                self.system.set_view(view)
            self.guard.reset()
            return
        self.system.rebuild()
        self.snes.setJacobian(self._jacobian, self.system.J, self.system.P)
        self.snes.getKSP().reset()
        self.guard.reset()

    # -- solve --------------------------------------------------------------------------
    def set_near_null_space(self, x_local: np.ndarray) -> None:
        """Collective. Rigid-body modes at x for GAMG (used only when the PC is gamg)."""
        pc = self.snes.getKSP().getPC()
        if self._near_null and self.system.kind == "assembled" and pc.getType() == "gamg":
            self.system.J.setNearNullSpace(self.layout.rigid_body_modes(x_local))

    def watch(self, stale) -> None:
        """Collective. Check ``stale(x)`` (collective, x the own positions (n, 3), the same
        answer on every rank) after each Newton iteration (not at the start) of a
        :meth:`solve` with ``watch=True``: once it is true the solve stops, with the
        iterate written back and ``SolveResult.stale`` set, so that the caller can refresh
        what went stale (the neighbour lists) and go on from there instead of converging
        on a stale problem first. PETSc's default test decides everything else."""
        self._stale = stale
        self.snes.setConvergenceTest(self._converged)

    def _converged(self, snes, its, norms) -> int:
        """The SNES convergence test with :meth:`watch`: PETSc's default, and a stop when
        the watched state went stale while the default says go on."""
        reason = snes_converged_default(snes, its, *norms)
        self.fnorms.append(float(norms[2]))
        if reason == 0 and its > 0 and self._watching and \
                self._stale(snes.getSolution().getArray(readonly=True).reshape(-1, 3)):
            self._stopped_stale = True
            return PETSc.SNES.ConvergedReason.CONVERGED_ITS
        return reason

    def residual_array(self) -> np.ndarray:
        """The own residual rows at the current iterate (n, 3), for a watch's predicate:
        what the convergence test after a Newton iteration measured (read-only)."""
        return self.snes.getFunction()[0].getArray(readonly=True).reshape(-1, 3)

    def solve(self, x_local: np.ndarray, watch: bool = True) -> SolveResult:
        """Collective. Solve from the guess x_local (n, 3); on success (and on a stop by
        :meth:`watch`, with ``watch``) x_local is updated."""
        self.problem.apply_constraints(x_local)
        self.x.getArray()[:] = x_local.ravel()
        self._watching = watch and getattr(self, "_stale", None) is not None
        self._stopped_stale = False
        self.fnorms = []  # this solve's residual norms, by iteration (with a watch)
        self._domain_error = False
        self._energy_cache = None  # the state (time, growth, sets) may have changed since
        self.set_near_null_space(x_local)
        with _Event("SNESSolve"):
            try:
                self.snes.solve(None, self.x)
            except PETSc.Error as exc:  # a failed factorisation etc.: report, do not crash
                return SolveResult(False, f"PETSc error {exc.ierr}", self.snes.getIterationNumber(),
                                   self.snes.getLinearSolveIterations(), self._domain_error, np.nan)
        reason = self.snes.getConvergedReason()
        its = self.snes.getIterationNumber()
        fnorm = float(self.snes.getFunctionNorm())
        if self._stopped_stale:
            x_local.ravel()[:] = self.x.getArray(readonly=True)
            return SolveResult(False, "STOPPED_STALE", its, self.snes.getLinearSolveIterations(), False, fnorm,
                               stale=True)
        name = _REASONS.get(reason, str(reason))
        atol = self.snes.getTolerances()[1]
        if reason == PETSc.SNES.ConvergedReason.DIVERGED_LINE_SEARCH and fnorm <= FLOOR_FACTOR * atol \
                and self._at_energy_floor():
            reason, name = 1, "CONVERGED_ENERGY_FLOOR"
        if reason == PETSc.SNES.ConvergedReason.CONVERGED_SNORM_RELATIVE and fnorm > max(FLOOR_FACTOR * atol, ATOL):
            # a line search creeping by tiny steps far from equilibrium (residual above the
            # default tolerance, the energy's floor): a stall, not a solution
            reason, name = -1, "DIVERGED_STALLED_STEP"
        result = SolveResult(reason > 0, name, its,
                             self.snes.getLinearSolveIterations(),
                             self._domain_error or reason == PETSc.SNES.ConvergedReason.DIVERGED_FUNCTION_DOMAIN,
                             fnorm)
        if result.converged:
            x_local.ravel()[:] = self.x.getArray(readonly=True)
        return result

    def _at_energy_floor(self) -> bool:
        """Did the last line search fail only because the energy could not tell its trial
        points from the current state (every |ΔE| at round-off)?"""
        e = self._line_energies
        if len(e) < 2 or not np.isfinite(e[0]):
            return False
        return max(abs(v - e[0]) for v in e[1:] if np.isfinite(v)) <= FLOOR_RTOL * max(abs(e[0]), 1e-300) \
            if any(np.isfinite(v) for v in e[1:]) else False

    def destroy(self) -> None:
        if self._destroyed:
            return
        self._destroyed = True
        _LIVE.discard(self)
        if getattr(self, "defaults", None) is not None:
            self.defaults.release()
        # (getattr: also a solver whose construction failed half-way)
        if getattr(self, "guard", None) is not None:
            self.guard.destroy()
        for name in ("snes", "x", "r"):
            obj = getattr(self, name, None)
            if obj is not None:
                obj.destroy()
        if getattr(self, "system", None) is not None:
            self.system.destroy()
        # a destroyed SNES keeps its callbacks (bound methods: a reference cycle), so drop
        # every large attribute now (docs/incidents.md#solver-cycle)
        for name in ("problem", "layout", "exchange", "cells", "system", "_x_loc", "_r_loc", "_energy_cache",
                     "_stale", "snes", "guard", "x", "r"):
            if name in self.__dict__:
                setattr(self, name, None)


class _Event:
    def __init__(self, name):
        self.ev = event(name)

    def __enter__(self):
        self.ev.begin()

    def __exit__(self, *exc):
        self.ev.end()
