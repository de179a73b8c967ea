#!/bin/bash
# Templated PBS/Torque job for hpccell:
#   qsub -l select=1:ncpus=4:mpiprocs=4 -v SCENE=compression,OUT=out/job jobs/pbs.sh
#PBS -N hpccell
#PBS -l walltime=01:00:00
#PBS -j oe
set -euo pipefail
cd "${PBS_O_WORKDIR:-.}"
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1
NP=$(wc -l < "${PBS_NODEFILE:-/dev/null}" 2>/dev/null || echo 1)
[ "$NP" -ge 1 ] || NP=1
SCENE=${SCENE:-compression}
OUT=${OUT:-out/pbs-${PBS_JOBID:-local}}
# shellcheck disable=SC2086
mpirun -n "$NP" --bind-to core .venv/bin/hpccell run "$SCENE" --out "$OUT" ${HPCCELL_ARGS:-} ${PETSC_ARGS:-}
