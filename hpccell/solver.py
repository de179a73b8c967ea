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
from hpccell.petsc import (OWN_OPTIONS, PETSc, Layout, NonzeroCopy, ensure_petsc_arrays, OptionDefaults, event,
                           get_lag_preconditioner, release_writers, set_direct_solver, set_function_domain_error,
                           set_lag_preconditioner, snes_converged_default)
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
    """Owns the SNES, its KSP/PC and the Jacobian; ``problem`` supplies local physics.

    Collective (construction and :meth:`solve`).
    """

    def __init__(self, problem: Problem, layout: Layout, prefix: str = "", near_null_space: bool = True,
                 exchange=None, max_step: float = np.inf, cells: np.ndarray | None = None,
                 held_cells: np.ndarray | None = None):
        """``cells``: the own cells' node ranges (``node_ptr``, own-node numbering) of a
        problem made of cells; it makes the two-level cell-block preconditioner with
        truncated CG the default linear solver (:mod:`hpccell.cellpc`). ``held_cells``:
        a mask of those whose DOFs are all prescribed (:class:`hpccell.cellpc.CellLayout`)."""
        self.problem = problem
        self.layout = layout
        self.exchange = exchange  # hpccell.halo.GhostExchange when the problem has ghost nodes
        self.mpi = layout.mpi
        self.prefix = prefix
        self.defaults = OptionDefaults()  # the option defaults it put into the database
        self._destroyed = False
        _LIVE.add(self)
        self._init_cells(cells, held_cells)
        self._init_matrices(PETSc.Options(prefix))
        self._init_snes(PETSc.Options(prefix), near_null_space)
        # the line search's precheck: a descent direction of bounded length (hpccell/descent.py)
        self.guard = DescentGuard(self, max_step)

    @property
    def n_shifted(self) -> int:
        """Newton directions replaced by a shifted solve so far."""
        return self.guard.n_shifted

    def _init_cells(self, cells, held_cells=None) -> None:
        """Collective. The two-level solver's cell layout and coarse space, for a problem
        of cells whose blocks fit (else the direct solver)."""
        self.cells = None
        self.prolongation = None
        self._nonzero = None  # matrix name -> [NonzeroCopy, up to date]
        if cells is not None:
            from hpccell import cellpc
            largest = int(np.diff(cells).max()) if len(cells) > 1 else 0
            if 3 * self.mpi.allreduce(largest, op=_MPI_MAX) > cellpc.MAX_BLOCK:
                cells = None  # fine cells: dense blocks would not fit; the direct solver
        if cells is not None:
            self.cells = cellpc.CellLayout(cells, held_cells)
            # the coarse space: each cell's rigid modes (docs/solvers.md#coarse-space)
            self.prolongation = cellpc.Prolongation(self.cells, self.layout.petsc_comm)
            self.krylov = cellpc.TruncatedCG()
            self.blocks = None
            # the Krylov products with copies of the matrices without their zero entries
            # (-newton_nonzero_products, on by default; docs/solvers.md#nonzero-products),
            # made on first use after each Jacobian
            if PETSc.Options(self.prefix).getBool("newton_nonzero_products", True):
                self._nonzero = {}
                self.krylov.products = self._products

    def _init_matrices(self, opts) -> None:
        """The Newton matrix (the exact tangent, or its element-wise positive
        semi-definite projection: -newton_tangent), the preconditioner's (a second one
        when -newton_pc_tangent differs), the vectors."""
        problem, layout, prefix, cells = self.problem, self.layout, self.prefix, self.cells
        pat = problem.pattern
        ensure_petsc_arrays(pat, layout.n_local)
        self.vals = np.zeros(pat.nnz)
        self._pattern = pat  # its matrices are written in place (release_writers on reset)
        self.A = layout.create_matrix(pat)
        self.tangent_mode = opts.getString("newton_tangent", "exact")
        self._pc_tangent_set = opts.hasName("newton_pc_tangent")
        self.pc_tangent = opts.getString("newton_pc_tangent", "projected" if cells is not None else "exact")
        for key, v in (("newton_tangent", self.tangent_mode), ("newton_pc_tangent", self.pc_tangent)):
            if v not in OWN_OPTIONS[key]:
                raise ValueError(f"-{prefix}{key}: expected exact or projected, got {v!r}")
        self.Pm = self.A.duplicate(copy=False) if self.pc_tangent != self.tangent_mode else None
        self.pvals = np.zeros(pat.nnz) if self.Pm is not None else None
        self.x = layout.create_vec()
        self.r = layout.create_vec()
        self._x_loc = np.empty((problem.n_nodes, 3))
        self._r_loc = np.empty((problem.n_nodes, 3))
        self._domain_error = False
        self._energy_cache = None

    def _init_snes(self, opts, near_null_space: bool) -> None:
        """Collective. SNES (newtonls, backtracking on the energy, the descent precheck),
        its linear solver, Eisenstat-Walker, the preconditioner lag, the options; the
        shifted solve's own KSP."""
        layout, prefix = self.layout, self.prefix
        self.snes = PETSc.SNES().create(comm=layout.petsc_comm)
        self.snes.setOptionsPrefix(prefix)
        self.snes.setType("newtonls")
        self.snes.setTolerances(rtol=1e-10, atol=ATOL, stol=1e-12, max_it=40)
        self.snes.setObjective(self._objective)
        self.snes.setFunction(self._function, self.r)
        self.snes.setJacobian(self._jacobian, self.A, self.Pm if self.Pm is not None else self.A)
        # backtracking on the objective (energy); newtonls' default, made explicit
        if hasattr(self.snes, "getLineSearch"):  # petsc4py >= 3.19
            self.snes.getLineSearch().setType("bt")
        else:
            self.defaults.set(prefix, {"snes_linesearch_type": "bt"})
        ksp = self.snes.getKSP()
        self._configure_ksp(ksp)
        # inexact Newton for the two-level solver (-newton_ksp_ew, on by default): the
        # linear tolerance follows the residual (Eisenstat-Walker, set per Newton
        # iteration in _jacobian; PETSc's own -snes_ksp_ew is attached at SNES set-up to a
        # KSP that a pattern rebuild replaces), and the last steps, below EW_FINISH times
        # the absolute tolerance, are exact ones at cellpc.LINEAR_RTOL, so that rank
        # counts end on the same converged state to round-off
        self.ew = EisenstatWalker(EW_RTOL_MAX, opts.getReal("newton_ksp_ew_finish", EW_FINISH)) \
            if self.cells is not None and opts.getBool("newton_ksp_ew", True) else None
        # the preconditioner rebuilt at every PC_LAG-th Newton iteration of a solve
        # (PETSc's -snes_lag_preconditioner, which overrides it; _jacobian then keeps the
        # two-level solver's coarse space with the set-up it belongs to)
        if self.cells is not None:
            set_lag_preconditioner(self.snes, PC_LAG)
        self.pc_setups = 0
        self._near_null = near_null_space
        self.snes.setLineSearchPreCheck(self._precheck)  # DescentGuard.precheck, made in __init__
        self.snes.setFromOptions()
        if self.Pm is not None and not self._pc_tangent_set and self.snes.getKSP().getType() != PETSc.KSP.Type.PYTHON:
            # another linear solver chosen by option (e.g. the direct one): it solves with
            # the preconditioner's matrix, which must then be the Newton matrix
            self.Pm.destroy()
            self.Pm, self.pvals, self.pc_tangent = None, None, self.tangent_mode
            self.snes.setJacobian(self._jacobian, self.A, self.A)
        self._line_energies: list[float] = []

    def _configure_ksp(self, ksp: PETSc.KSP) -> None:
        """The default linear solver on ksp: the two-level cell-block preconditioner with
        truncated CG for a problem of cells, else the direct solver (options may change
        either before setFromOptions)."""
        set_direct_solver(ksp, self.defaults, self.mpi.size == 1)
        if self.cells is not None:
            from hpccell import cellpc
            self.blocks = cellpc.configure_two_level(ksp, self.cells, self.prolongation, self.krylov, self.defaults)
            self.blocks.source = lambda P: self.layout.diagonal_csr(P, self.problem.pattern)

    def linear_stats(self) -> dict:
        """Counts of the Krylov solver's exits and the cell blocks clamped (two-level
        solver only; empty otherwise)."""
        if self.cells is None:
            return {}
        return {"krylov_exits": dict(self.krylov.exits),
                "blocks_clamped": 0 if self.blocks is None else self.blocks.clamped}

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
        with _Event("Assembly"):
            x = self._local(X)
            if P != J and self.tangent_mode == "exact" and self.pc_tangent == "projected":
                self.problem.tangents(x, self.vals, self.pvals)  # both in one pass
            else:
                self.problem.tangent(x, self.vals, psd=self.tangent_mode == "projected")
                if P != J:
                    self.problem.tangent(x, self.pvals, psd=self.pc_tangent == "projected")
            self.layout.set_matrix_values(J, self.problem.pattern, self.vals)
            if P != J:
                self.layout.set_matrix_values(P, self.problem.pattern, self.pvals)
        if self.cells is not None:
            # a lagged iteration keeps the last set-up (blocks, coarse space and its
            # factorisation: additive, B⁻¹ + P A_c⁻¹ Pᵀ stays SPD whatever the lag)
            lag = get_lag_preconditioner(snes)
            lagged = self.pc_setups > 0 and (lag == -1 or (lag > 1 and snes.getIterationNumber() % lag != 0))
            if not lagged:  # the coarse space: each cell's rigid modes at X
                x_own = X.getArray(readonly=True).reshape(-1, 3)
                self.cells.x = x_own
                self.prolongation.update(x_own)
                self.pc_setups += 1
        if self._nonzero:
            for entry in self._nonzero.values():
                entry[1] = False
        if self.ew is not None:
            self.ew.set_tolerance(snes)

    def _products(self, M: PETSc.Mat) -> PETSc.Mat:
        """Collective. The matrix the Krylov method multiplies by in M's place: the copy
        of the Newton matrix (or of the preconditioner's) without its zero entries, made
        from the values of the last Jacobian on first use (:class:`NonzeroCopy`)."""
        if M.handle == self.A.handle:
            key, vals = "A", self.vals
        elif self.Pm is not None and M.handle == self.Pm.handle:
            key, vals = "P", self.pvals
        else:
            return M
        entry = self._nonzero.get(key)
        if entry is None:
            entry = self._nonzero[key] = [NonzeroCopy(self.layout.petsc_comm), False]
        if not entry[1]:
            entry[0].update(M, self._pattern, vals[:len(self._pattern.indices_petsc)])
            entry[1] = True
        return entry[0].mat

    def nonzero_stats(self) -> dict:
        """Copies without zeros made and refilled in place, per matrix (empty when off)."""
        return {k: {"builds": e[0].builds, "reuses": e[0].reuses} for k, e in (self._nonzero or {}).items()}

    def _precheck(self, X, Y, *args) -> bool:
        self._line_energies = []  # the line search that follows evaluates E(X), then trials
        return self.guard.precheck(Y)

    def release_values(self) -> None:
        """Drop the tangents' value arrays before a pattern rebuild (:meth:`reset_pattern`
        allocates them for the new pattern); no Jacobian may be evaluated in between."""
        self.vals = self.pvals = None

    def reset_pattern(self, exchange=None) -> None:
        """Collective. A new Jacobian matrix for the problem's rebuilt pattern (and the
        ghost exchange that goes with its ghost nodes, when they changed)."""
        if exchange is not None:
            self.exchange = exchange
        self._x_loc = np.empty((self.problem.n_nodes, 3))
        self._r_loc = np.empty((self.problem.n_nodes, 3))
        pat = self.problem.pattern
        ensure_petsc_arrays(pat, self.layout.n_local)
        self.vals = np.zeros(pat.nnz)
        release_writers(self._pattern)  # the old matrices' in-place writers (petsc.DirectValues)
        self._drop_nonzero_copies()
        self._pattern = pat
        old = self.A
        self.A = self.layout.create_matrix(pat)
        old_p = self.Pm
        if old_p is not None:
            self.Pm = self.A.duplicate(copy=False)  # the same structure, a copy of it (not a rebuild)
            self.pvals = np.zeros(pat.nnz)
            old_p.destroy()
        self.snes.setJacobian(self._jacobian, self.A, self.Pm if self.Pm is not None else self.A)
        if self.cells is not None:  # a fresh two-level solver on the new pattern
            ksp = PETSc.KSP().create(comm=self.layout.petsc_comm)
            ksp.setOptionsPrefix(self.prefix)
            self._configure_ksp(ksp)
            ksp.setFromOptions()
            old_ksp = self.snes.getKSP()
            self.snes.setKSP(ksp)
            old_ksp.destroy()
            ksp.destroy()  # the SNES holds its reference
        else:
            self.snes.getKSP().reset()
        self.guard.reset()
        old.destroy()

    # -- solve --------------------------------------------------------------------------
    def set_near_null_space(self, x_local: np.ndarray) -> None:
        """Collective. Rigid-body modes at x for GAMG (used only when the PC is gamg)."""
        pc = self.snes.getKSP().getPC()
        if self._near_null and pc.getType() == "gamg":
            self.A.setNearNullSpace(self.layout.rigid_body_modes(x_local))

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
        release_writers(getattr(self, "_pattern", None))
        if getattr(self, "prolongation", None) is not None:
            self.prolongation.destroy()
        self._drop_nonzero_copies()
        # (getattr: also a solver whose construction failed half-way)
        if getattr(self, "guard", None) is not None:
            self.guard.destroy()
        for name in ("snes", "A", "Pm", "x", "r"):
            obj = getattr(self, name, None)
            if obj is not None:
                obj.destroy()
        # a destroyed SNES keeps its callbacks (bound methods: a reference cycle), so drop
        # every large attribute now (docs/incidents.md#solver-cycle)
        for name in ("problem", "layout", "exchange", "cells", "prolongation", "krylov", "blocks", "vals",
                     "pvals", "_pattern", "_x_loc", "_r_loc", "_energy_cache", "_stale", "snes", "guard", "A", "Pm",
                     "x", "r", "_nonzero"):
            if name in self.__dict__:
                setattr(self, name, None)

    def _drop_nonzero_copies(self) -> None:
        """Collective. The copies without zeros (a pattern rebuild or the end)."""
        for entry in (getattr(self, "_nonzero", None) or {}).values():
            entry[0].destroy()
            entry[1] = False


class _Event:
    def __init__(self, name):
        self.ev = event(name)

    def __enter__(self):
        self.ev.begin()

    def __exit__(self, *exc):
        self.ev.end()
