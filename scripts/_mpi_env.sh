# Sourced by scripts/run and scripts/test: Open MPI settings users never have to know.
if [ "$(id -u)" -eq 0 ]; then
  export OMPI_ALLOW_RUN_AS_ROOT=1 OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1
fi
# one thread per rank; numba's JIT cache stays inside the checkout
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1
# allow more ranks than cores (the tests use 3 ranks on 2 cores); quiet the
# "no high-speed network" warnings of containers. The flags live in scripts/mpirun.flags,
# which the Python harness (scripts/_benchlib.py) reads too.
MPIRUN_FLAGS="$(cat "$(dirname "${BASH_SOURCE[0]}")/mpirun.flags")"
