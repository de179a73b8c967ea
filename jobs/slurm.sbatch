#!/bin/bash
# Templated Slurm job for hpccell: one script for every rank count and scene.
#   sbatch --nodes=1 --ntasks=2 --export=ALL,SCENE=compression,OUT=out/job,HPCCELL_ARGS="--set loading.steps=100" jobs/slurm.sbatch
# Values come from sbatch options and the SCENE / OUT / HPCCELL_ARGS / PETSC_ARGS variables.
#SBATCH --job-name=hpccell
#SBATCH --output=hpccell-%j.out
#SBATCH --time=01:00:00
set -euo pipefail
cd "${SLURM_SUBMIT_DIR:-.}"
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1
[ "$(id -u)" -eq 0 ] && export OMPI_ALLOW_RUN_AS_ROOT=1 OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1
SCENE=${SCENE:-compression}
OUT=${OUT:-out/slurm-${SLURM_JOB_ID:-local}}
BIND=${BIND:-core}
mkdir -p "$OUT"
if [ "${BENCH:-}" = "scaling" ]; then
  # strong scaling of one lattice at 1 rank and at this job's rank count (jobs/README.md)
  .venv/bin/python scripts/bench_scaling.py --ranks 1 "${SLURM_NTASKS:-1}" --oversubscribed --n "${LATTICE_N:-10}" \
      --bind "$BIND" --json "$OUT/bench_scaling.json" ${BENCH_ARGS:-}
  exit 0
fi
# shellcheck disable=SC2086
mpirun -n "${SLURM_NTASKS:-1}" --bind-to "$BIND" .venv/bin/hpccell run "$SCENE" --out "$OUT" ${HPCCELL_ARGS:-} ${PETSC_ARGS:-}
