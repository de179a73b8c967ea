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
rm -f "$OUT/exit_status"
# the scheduler's SIGTERM (the time limit, a cancel) and SIGUSR1 reach this shell: pass
# them on to mpirun as SIGUSR1, which it forwards to the ranks (they write a checkpoint
# and stop with status 4); SIGTERM itself makes mpirun kill the ranks after 2 x
# odls_base_sigkill_timeout seconds, raised here from 1 so that a checkpoint under way
# can finish when the ranks get the SIGTERM directly (docs/checkpoints.md#signals)
export OMPI_MCA_odls_base_sigkill_timeout=${SIGKILL_TIMEOUT:-10}
# shellcheck disable=SC2086
mpirun -n "${SLURM_NTASKS:-1}" --bind-to "$BIND" .venv/bin/hpccell run "$SCENE" --out "$OUT" ${HPCCELL_ARGS:-} ${PETSC_ARGS:-} &
pid=$!
trap 'kill -USR1 $pid 2>/dev/null' USR1 TERM
rc=0
wait $pid || rc=$?
while kill -0 $pid 2>/dev/null; do rc=0; wait $pid || rc=$?; done  # wait again after a trapped signal
# the ranks' own status: mpirun returns 1 when it was signalled itself, whatever the
# ranks returned (docs/checkpoints.md#signals)
[ -s "$OUT/exit_status" ] && rc=$(cut -d' ' -f1 "$OUT/exit_status")
echo "hpccell: status $rc ($(cat "$OUT/exit_status" 2>/dev/null || echo 'no exit_status: the ranks were killed'))"
exit "$rc"
