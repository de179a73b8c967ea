# Sourced by scripts/run and scripts/test: Open MPI settings users never have to know.
if [ "$(id -u)" -eq 0 ]; then
  export OMPI_ALLOW_RUN_AS_ROOT=1 OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1
fi
# one thread per rank; numba's JIT cache stays inside the checkout
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1
# allow more ranks than cores (the tests use 3 ranks on 2 cores); quiet the
# "no high-speed network" warnings of containers
MPIRUN_FLAGS="--oversubscribe --bind-to none --mca btl_vader_single_copy_mechanism none"
