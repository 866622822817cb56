#!/usr/bin/env bash
# One run of a study plan as one task of a Slurm job array (docs/remote.md, "Slurm"): array task
# K runs the plan's K-th run (`scripts/study PLAN --only K`, in `--dry-run`'s order), starting it,
# resuming it from its checkpoint, or skipping it when it is finished. scripts/slurm/submit-study
# submits the whole array and a report job after it; by hand, from the checkout:
#
#   sbatch --array=0-$(( $(scripts/study PLAN --count) - 1 )) --cpus-per-task=2 scripts/slurm/study.sbatch PLAN
#
# Stopping, as scripts/slurm/run.sbatch: SIGTERM checkpoints the run and exits 75; SIGUSR1 (sent
# 2 minutes before the time limit) does the same and then requeues the task. A requeued task
# resumes its run: the same config and seed give the same policy bytes as an undisturbed run.
#
# Environment: HDCA_FARM_ROOT (the checkout [default: $SLURM_SUBMIT_DIR]); STUDY_BIN and
# STUDY_NO_BUILD as for scripts/study (submit-study builds once and sets STUDY_NO_BUILD=1).
#SBATCH --job-name=hdca-study
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --signal=B:USR1@120
set -euo pipefail

die() { echo "study.sbatch: $*" >&2; exit 2; }

[[ -n "${SLURM_ARRAY_TASK_ID:-}" ]] || die "not a Slurm array task: submit it with sbatch --array=0-N (see its header)"
[[ $# == 1 ]] || die "usage: sbatch --array=0-N [SBATCH OPTIONS] scripts/slurm/study.sbatch PLAN"
root="${HDCA_FARM_ROOT:-${SLURM_SUBMIT_DIR:-$PWD}}"
[[ -x "$root/scripts/study" ]] \
    || die "$root is not an hdca-farm checkout (no scripts/study): submit from it or set HDCA_FARM_ROOT"
plan="$1"
k="$SLURM_ARRAY_TASK_ID"
echo "study.sbatch: job ${SLURM_ARRAY_JOB_ID}_$k (restart ${SLURM_RESTART_COUNT:-0}): $plan run $k"

stop_signal=""
on_signal() {
    stop_signal="$1"
    echo "study.sbatch: SIG$1: stopping the run at a checkpoint"
    # SIGTERM from Slurm (scancel, a requeue, the time limit) reaches every process of the job
    # already; SIGUSR1 (the time limit's warning) only this shell, so pass that one on.
    if [[ "$1" != TERM && -n "${study_pid:-}" ]]; then
        kill -TERM "$study_pid" 2>/dev/null || true
    fi
}
trap 'on_signal TERM' TERM
trap 'on_signal USR1' USR1
trap 'on_signal INT' INT

"$root/scripts/study" "$plan" --only "$k" &
study_pid=$!
while kill -0 "$study_pid" 2>/dev/null; do
    sleep 1 &
    wait $! 2>/dev/null || true
done
rc=0
wait "$study_pid" || rc=$?
if [[ "$rc" == 130 ]]; then
    if [[ "$stop_signal" == USR1 ]]; then
        echo "study.sbatch: requeueing ${SLURM_ARRAY_JOB_ID}_$k to go on from the checkpoint"
        if scontrol requeue "${SLURM_ARRAY_JOB_ID}_$k"; then
            # Let the requeue end this instance (see run.sbatch): slurmd refuses to launch again
            # a batch job it saw finish before the requeue landed.
            for _ in $(seq 120); do
                [[ "$stop_signal" == TERM ]] && break
                sleep 1 &
                wait $! 2>/dev/null || true
            done
        else
            echo "study.sbatch: scontrol requeue failed; resubmit to resume" >&2
        fi
    fi
    echo "study.sbatch: stopped at a checkpoint; a requeue (or the same command) resumes it (exit 75)"
    exit 75
fi
echo "study.sbatch: exit $rc"
exit "$rc"
