import os as _os

__version__ = "0.1.0"

# One BLAS/OpenMP thread per MPI rank unless the user chose otherwise: the kernels are
# small (3x3 per tet), and a threaded OpenBLAS spinning on cores that other ranks (or
# other runs) use made np.linalg.inv over 10^3 tets take 0.5 s instead of 1 ms. Takes
# effect when hpccell is imported before numpy (the CLI, the scripts).
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")
