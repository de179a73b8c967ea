#!/bin/bash
# A self-resubmitting chain for long growth runs: each job runs until its time limit is
# near, Slurm sends SIGUSR1 (--signal), mpirun forwards it, hpccell writes a checkpoint
# and exits with status 4; the job then resubmits itself, and the next one restarts from
# the newest valid checkpoint, until the scene's time.end is reached (status 0).
#   sbatch --ntasks=2 --time=02:00:00 --export=ALL,SCENE=cluster,OUT=out/chain jobs/chain.sbatch
# SCENE, OUT, HPCCELL_ARGS (e.g. "--set time.end=200"), MAX_JOBS (default 50) as in
# jobs/slurm.sbatch; CHAIN_SBATCH_ARGS are passed to each resubmission (e.g. --output). Any other failure (status 2 bad input, 3 a step that cannot be taken)
# ends the chain.
#SBATCH --job-name=hpccell-chain
#SBATCH --output=hpccell-chain-%j.out
#SBATCH --signal=B:USR1@120
set -uo pipefail
cd "${SLURM_SUBMIT_DIR:-.}"
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1
[ "$(id -u)" -eq 0 ] && export OMPI_ALLOW_RUN_AS_ROOT=1 OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1
SCENE=${SCENE:-cluster}
OUT=${OUT:-out/chain}
BIND=${BIND:-none}
LINK=${CHAIN_LINK:-1}
MAX_JOBS=${MAX_JOBS:-50}
mkdir -p "$OUT"
restart=()
if ls "$OUT"/checkpoints/ckpt_*.h5 >/dev/null 2>&1; then restart=(--restart latest); fi
echo "[chain] link $LINK of at most $MAX_JOBS: hpccell run $SCENE --out $OUT ${restart[*]}"
rm -f "$OUT/exit_status"
export OMPI_MCA_odls_base_sigkill_timeout=${SIGKILL_TIMEOUT:-10}  # docs/checkpoints.md#signals
# shellcheck disable=SC2086
mpirun -n "${SLURM_NTASKS:-1}" --oversubscribe --bind-to "$BIND" .venv/bin/hpccell run "$SCENE" --out "$OUT" \
    "${restart[@]}" ${HPCCELL_ARGS:-} &
pid=$!
# SIGUSR1 (--signal=B:USR1) and SIGTERM (scancel, the time limit) reach the batch shell:
# both go on to mpirun as SIGUSR1, which it forwards to the ranks (SIGTERM it would treat
# as an abort and return 1); the ranks then write a checkpoint and stop with status 4
trap 'kill -USR1 $pid 2>/dev/null' USR1 TERM
wait $pid; rc=$?
while kill -0 $pid 2>/dev/null; do wait $pid; rc=$?; done  # wait again after a trapped signal
# the ranks' own status (mpirun returns 1 when it was signalled itself, e.g. by the time
# limit's SIGTERM to every process of the job): docs/checkpoints.md#signals
[ -s "$OUT/exit_status" ] && rc=$(cut -d' ' -f1 "$OUT/exit_status")
echo "[chain] link $LINK ended with status $rc ($(cat "$OUT/exit_status" 2>/dev/null || echo 'no exit_status'))"
if [ $rc -eq 4 ] && [ "$LINK" -lt "$MAX_JOBS" ]; then
  # shellcheck disable=SC2086
  sbatch --export=ALL,CHAIN_LINK=$((LINK + 1)) ${CHAIN_SBATCH_ARGS:-} "${CHAIN_SCRIPT:-jobs/chain.sbatch}" || { echo "[chain] resubmission failed"; exit 1; }
  exit 0
fi
[ $rc -eq 0 ] && echo "[chain] finished: the scene's end time is reached"
exit $rc
