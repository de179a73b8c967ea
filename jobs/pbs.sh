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
BIND=${BIND:-core}
mkdir -p "$OUT"
if [ "${BENCH:-}" = "scaling" ]; then
  # strong scaling of one lattice at 1 rank and at this job's rank count (jobs/README.md)
  .venv/bin/python scripts/bench_scaling.py --ranks 1 "$NP" --oversubscribed --n "${LATTICE_N:-10}" \
      --bind "$BIND" --json "$OUT/bench_scaling.json" ${BENCH_ARGS:-}
  exit 0
fi
# shellcheck disable=SC2086
mpirun -n "$NP" --bind-to "$BIND" .venv/bin/hpccell run "$SCENE" --out "$OUT" ${HPCCELL_ARGS:-} ${PETSC_ARGS:-}
