"""Physical terms of the total potential, one module each.

Every term has the same small interface (see :class:`hpccell.physics.base.Term`): it
works on *local* arrays (current node positions ``x`` of shape (n, 3), float64, µm) and
returns its energy (nN·µm), adds its residual (the energy's gradient, nN) into an
(n, 3) array, and adds its tangent (the gradient's derivative) into the values array of
a CSR matrix through a scatter map built once from the sparsity pattern it declares.
No MPI, no PETSc, no files in here.
"""
from hpccell.physics.base import Term, TermContext, DomainError  # noqa: F401
