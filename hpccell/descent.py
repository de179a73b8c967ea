"""The Newton line search's precheck (:class:`DescentGuard`): every direction SNES tries
is made a descent direction of the energy, no longer than the step bound, with the
constrained DOFs' rows exact."""
from __future__ import annotations

from mpi4py import MPI

from hpccell.petsc import PETSc, set_direct_solver


class DescentGuard:
    """The precheck of one NonlinearSolver (``solver``: its Newton matrix, residual,
    problem and default linear solver).

    SNES passes Y = J⁻¹F (F = ∇E at X) and steps to X − λY. Away from equilibrium the
    tangent of a pre-stressed body is indefinite along weakly dragged rigid motions
    (rotation, rolling, sliding between frictionless neighbours); Y can then point uphill,
    or be huge along a nearly singular mode so that even tiny λ overshoot. A descent
    direction longer than ``max_step`` (µm; the one setting of the bound, the scene's
    ``contact.max_step`` for cluster runs) is scaled to it with the two-level solver
    (``step_mode`` "scale"); otherwise (``step_mode`` "shift", the direct solver, or a
    direction that points uphill) (J + τ D) Y = F, D = |diag J|, is solved for τ = 1e-3,
    1e-2, ... until F·Y > 0 and max |Y| <= max_step (a Levenberg-Marquardt / trust-region
    shift, starting a decade below the last τ that worked). Counts: ``n_scaled``,
    ``n_shifted``."""

    def __init__(self, solver, max_step: float):
        self.solver = solver
        prefix = solver.prefix
        # the shifted solve of non-descent directions: its own KSP
        self.ksp = PETSc.KSP().create(comm=solver.layout.petsc_comm)
        self.ksp.setOptionsPrefix(prefix + "shift_")
        set_direct_solver(self.ksp, solver.defaults, solver.mpi.size == 1)
        self.ksp.setFromOptions()
        self.shifted = None  # J + τ D, made at the first shift
        self.y = solver.x.duplicate()
        self.n_shifted = 0
        self.max_step = float(max_step)
        krylov = solver.system.kind == "two-level"
        self.step_mode = "scale" if krylov else "shift"
        self.n_scaled = 0
        self.last_tau = 1e-3

    def precheck(self, Y) -> bool:
        """Collective. Make Y (the Newton direction at the solver's residual) a descent
        direction of bounded length; True when Y changed."""
        s = self.solver
        F = s.r
        exact_rows = self.exact_constrained_rows(Y, F)
        descent = Y.dot(F) > 0.0
        longest = Y.norm(PETSc.NormType.NORM_INFINITY)
        if descent and longest <= self.max_step:
            return exact_rows
        if descent and self.step_mode == "scale":  # a descent direction, only too long: shorten it
            Y.scale(self.max_step / longest)
            self.n_scaled += 1
            return True
        if s.system.kind != "assembled":  # truncated CG returns descent directions: none to shift
            return exact_rows
        A = s.A
        if self.shifted is None:
            self.shifted = A.duplicate(copy=False)
        d = A.getDiagonal()
        d.abs()
        # start a decade below the shift that worked last (a trust region remembers its
        # radius): fewer factorisations when every step of a solve needs one
        tau = max(1e-3, 0.1 * self.last_tau) if self.n_shifted else 1e-3
        for _ in range(14):
            A.copy(self.shifted, structure=PETSc.Mat.Structure.SAME_NONZERO_PATTERN)
            dd = d.copy()
            dd.scale(tau)
            self.shifted.setDiagonal(dd, addv=PETSc.InsertMode.ADD_VALUES)
            self.ksp.setOperators(self.shifted)
            self.ksp.solve(F, self.y)
            if self.y.dot(F) > 0.0 and self.y.norm(PETSc.NormType.NORM_INFINITY) <= self.max_step:
                self.y.copy(Y)
                self.n_shifted += 1
                self.last_tau = tau
                return True
            tau *= 10.0
        return False

    def exact_constrained_rows(self, Y, F) -> bool:
        """Collective. The constrained DOFs' rows of J are the identity, so their exact
        Newton step is F there (x − x̄). An iterative solve leaves round-off of the order
        of rtol·‖F‖ in them (the coarse space couples every DOF of a cell): put the exact
        value back. Otherwise the constrained DOFs drift off x̄ by that round-off, and
        near convergence the work of their reaction forces along the drift outweighs
        the energy decrease of the free DOFs: the line search stalls at a residual that
        depends on the rank count. True when any rank has constrained DOFs."""
        fixed = self.solver.problem.fixed_dofs
        if self.solver.mpi.allreduce(len(fixed), op=MPI.MAX) == 0:
            return False
        if len(fixed):
            Y.getArray()[fixed] = F.getArray(readonly=True)[fixed]
        return True

    def reset(self) -> None:
        """Collective. After a pattern rebuild: the shifted matrix goes (a new one on the
        next shift), the KSP forgets the old operators."""
        self.ksp.reset()
        if self.shifted is not None:
            self.shifted.destroy()
            self.shifted = None

    def destroy(self) -> None:
        for obj in (self.ksp, self.shifted, self.y):
            if obj is not None:
                obj.destroy()
        self.ksp = self.shifted = self.y = None
        self.solver = None

