#!/usr/bin/env bash
# One hdca-farm run across the nodes of a Slurm allocation (docs/remote.md, "Slurm"). Submit it
# from the hdca-farm checkout (or set HDCA_FARM_ROOT), with Slurm's options and then the run:
#
#   sbatch --nodes=4 --cpus-per-task=32 scripts/slurm/run.sbatch RUN_DIR --env Humanoid --seed 1
#
# The batch step (on the allocation's first node) runs the head, `hdca-farm start --run-dir
# RUN_DIR ...` with no workers of its own, listening on that node's Slurm address (NodeAddr); one
# `srun` step starts a `host-agent` on every node, the first included, each with
# $SLURM_CPUS_PER_TASK workers. A run directory with a checkpoint is resumed instead (the flags
# after RUN_DIR are then the ones it was started with, already in its config.toml), so the same
# command serves a requeued job; a finished run exits 0 at once.
#
# Stopping: on SIGTERM (scancel, preemption's grace period, `scontrol requeue`, the time limit)
# the head checkpoints and stops, and the script exits 75 (EX_TEMPFAIL: "stopped before its end,
# resumable"; a cluster with RequeueExit=75 requeues it). On SIGUSR1, which `--signal=B:USR1@120`
# below sends 2 minutes before the time limit, it does the same and then requeues itself
# (`scontrol requeue`), so a run longer than the time limit goes on in the next job.
#
# Environment (all optional):
#   HDCA_FARM_ROOT     the checkout [default: $SLURM_SUBMIT_DIR]
#   HDCA_FARM_BIN      the hdca-farm binary with remote hosts [default: build target/remote/ once]
#   HDCA_FARM_PORT     the head's TCP port [default: 20000 + job id mod 20000]
#   HDCA_FARM_WORKERS  workers per node [default: $SLURM_CPUS_PER_TASK, else $SLURM_CPUS_ON_NODE]
#   HDCA_FARM_TLS_DIR  mutual TLS: a folder with one certificate folder per node, named as
#                      Slurm names the node (scripts/certs DIR host NODE ADDR); the first node's
#                      certificate must name its NodeAddr
#   HDCA_FARM_AUTH_DIR passwords: head.auth (the head's user:password lines) and NODE.auth (each
#                      node's own line, its user the node's name)
#SBATCH --job-name=hdca-farm
#SBATCH --ntasks-per-node=1
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --signal=B:USR1@120
set -euo pipefail

die() { echo "run.sbatch: $*" >&2; exit 2; }

[[ -n "${SLURM_JOB_ID:-}" ]] || die "not inside a Slurm job: submit it with sbatch"
[[ $# -ge 1 ]] || die "usage: sbatch [SBATCH OPTIONS] scripts/slurm/run.sbatch RUN_DIR [start flags...]"
run_dir="$1"
shift
# The head's workers and endpoint are this script's to set (the agents', Slurm's).
for arg in "$@"; do
    case "$arg" in
    --workers | --workers=* | --external | --external=* | --wait-workers | --wait-workers=* | --listen | --listen=* \
        | --tls-dir | --tls-dir=* | --tls-allow | --tls-allow=* | --auth-file | --auth-file=*)
        die "$arg: run.sbatch sets the head's workers and endpoint itself (HDCA_FARM_WORKERS, HDCA_FARM_TLS_DIR, HDCA_FARM_AUTH_DIR; see its header)" ;;
    esac
done
root="${HDCA_FARM_ROOT:-${SLURM_SUBMIT_DIR:-$PWD}}"
[[ -x "$root/scripts/hdca-farm" ]] \
    || die "$root is not an hdca-farm checkout (no scripts/hdca-farm): submit from it or set HDCA_FARM_ROOT"

# An assignment, not `eval "$(...)"`: eval of a failed substitution would return 0.
provision_env="$("$root/scripts/provision" --env)" || die "scripts/provision --env failed"
eval "$provision_env"
if [[ -n "${HDCA_FARM_BIN:-}" ]]; then
    bin="$HDCA_FARM_BIN"
else
    # Built once here, before any agent starts, rather than by every node at the same time.
    "$root/scripts/hdca-farm" host-agent --help >/dev/null
    bin="$root/target/remote/release/hdca-farm"
fi
[[ -x "$bin" ]] || die "$bin is not an executable"

node="${SLURMD_NODENAME:-$(hostname -s)}"
node_line="$(scontrol show node "$node" -o)" || die "scontrol show node $node failed"
addr="$(tr ' ' '\n' <<<"$node_line" | sed -n 's/^NodeAddr=//p')"
[[ -n "$addr" ]] || die "scontrol gives no NodeAddr for node $node"
port="${HDCA_FARM_PORT:-$(( 20000 + SLURM_JOB_ID % 20000 ))}"
nodes="${SLURM_JOB_NUM_NODES:-1}"
workers="${HDCA_FARM_WORKERS:-${SLURM_CPUS_PER_TASK:-${SLURM_CPUS_ON_NODE:-2}}}"

scheme=tcp
head_flags=()
if [[ -n "${HDCA_FARM_TLS_DIR:-}" ]]; then
    scheme=tls
    head_flags+=(--tls-dir "$HDCA_FARM_TLS_DIR/$node")
fi
endpoint="$scheme/$addr:$port"
if [[ -n "${HDCA_FARM_AUTH_DIR:-}" ]]; then
    head_flags+=(--auth-file "$HDCA_FARM_AUTH_DIR/head.auth")
fi

if [[ -f "$run_dir/status.json" ]] && grep -q '"state": *"finished"' "$run_dir/status.json"; then
    echo "run.sbatch: $run_dir is finished; nothing to do"
    exit 0
fi
if compgen -G "$run_dir/checkpoints/iter-*.json" >/dev/null; then
    what=resume
    head_cmd=("$bin" resume "$run_dir")
else
    what=start
    head_cmd=("$bin" start --run-dir "$run_dir" "$@")
fi
echo "run.sbatch: job $SLURM_JOB_ID (restart ${SLURM_RESTART_COUNT:-0}): $what $run_dir; head on $node at $endpoint," \
    "$nodes agent(s) x $workers workers"

stop_signal=""
on_signal() {
    stop_signal="$1"
    echo "run.sbatch: SIG$1: stopping the run at a checkpoint"
    [[ -n "${head_pid:-}" ]] && kill -TERM "$head_pid" 2>/dev/null || true
}
trap 'on_signal TERM' TERM
trap 'on_signal USR1' USR1
trap 'on_signal INT' INT

# An agent that ends with an error leaves a note named after its node here (the checkout is on
# the file system every node shares, as its binaries are): before the head's first iteration
# of this job, the head would otherwise wait for that node's workers for ever. A fresh folder
# each time, not one named by the job id alone: two clusters sharing a checkout number their
# jobs alike (seen when two test clusters both ran a job 1 and one read the other's note).
mkdir -p "$root/target/slurm"
notes="$(mktemp -d "$root/target/slurm/job-$SLURM_JOB_ID.XXXXXX")" || die "cannot make a folder under $root/target/slurm"
metrics_at_start=0
[[ -f "$run_dir/metrics.jsonl" ]] && metrics_at_start="$(wc -l <"$run_dir/metrics.jsonl")"

# Each agent's own TLS folder and password file are named after its node, which only the node
# knows: hence the small shell around it.
agent_script='
args=(host-agent --connect "$1" --workers "$2" --wait 300)
n="${SLURMD_NODENAME:-$(hostname -s)}"
[[ -n "${HDCA_FARM_TLS_DIR:-}" ]] && args+=(--tls-dir "$HDCA_FARM_TLS_DIR/$n")
[[ -n "${HDCA_FARM_AUTH_DIR:-}" ]] && args+=(--auth-file "$HDCA_FARM_AUTH_DIR/$n.auth")
rc=0
"$0" "${args[@]}" || rc=$?
[[ "$rc" == 0 ]] || echo "$rc" >"$3/$n"
exit "$rc"'
srun --overlap --nodes="$nodes" --ntasks="$nodes" --ntasks-per-node=1 --kill-on-bad-exit=0 \
    bash -c "$agent_script" "$bin" "$endpoint" "$workers" "$notes" &
agents_pid=$!

# (`${a[@]+"${a[@]}"}`: an empty array under `set -u` in bash before 4.4, as on older clusters.)
"${head_cmd[@]}" --workers 0 --listen "$endpoint" --wait-workers $(( nodes * workers )) ${head_flags[@]+"${head_flags[@]}"} &
head_pid=$!

# Wait for the head. Should an agent fail before this job's first iteration (a refused join, a
# head it cannot reach), or every agent end, the head would wait for workers for ever: stop it.
while kill -0 "$head_pid" 2>/dev/null; do
    if [[ -z "$stop_signal" ]]; then
        # Liveness first, the notes second: an agent writes its note before its srun task ends,
        # so once srun is seen gone every note is there to read.
        agents_alive=1
        kill -0 "$agents_pid" 2>/dev/null || agents_alive=0
        failed="$(ls "$notes" 2>/dev/null | tr '\n' ' ')" || failed=""
        metrics_now=0
        [[ -f "$run_dir/metrics.jsonl" ]] && metrics_now="$(wc -l <"$run_dir/metrics.jsonl")"
        if [[ -n "$failed" && "$metrics_now" == "$metrics_at_start" ]]; then
            echo "run.sbatch: the host agent on ${failed% } ended with an error before the first iteration; stopping the head" \
                "(see the agent's lines above)" >&2
            kill -TERM "$head_pid" 2>/dev/null || true
            stop_signal=agents
        elif [[ "$agents_alive" == 0 ]]; then
            echo "run.sbatch: every host agent has ended; stopping the head (see the agents' lines above)" >&2
            kill -TERM "$head_pid" 2>/dev/null || true
            stop_signal=agents
        fi
    fi
    sleep 1 &
    wait $! 2>/dev/null || true
done
rc=0
wait "$head_pid" || rc=$?

# The agents leave by themselves once the head is gone (host-agent --rejoin); do not wait long.
for _ in $(seq 30); do kill -0 "$agents_pid" 2>/dev/null || break; sleep 1; done
kill -TERM "$agents_pid" 2>/dev/null || true
wait "$agents_pid" 2>/dev/null || true

rm -rf "$notes"
if [[ "$rc" == 0 ]]; then
    echo "run.sbatch: $run_dir: $what ended (exit 0)"
    exit 0
fi
if [[ "$rc" == 130 ]]; then
    if [[ "$stop_signal" == agents ]]; then
        echo "run.sbatch: exit 1" >&2
        exit 1
    fi
    if [[ "$stop_signal" == USR1 ]]; then
        echo "run.sbatch: requeueing job $SLURM_JOB_ID to go on from the checkpoint"
        if scontrol requeue "$SLURM_JOB_ID"; then
            # Let the requeue end this instance (SIGTERM) rather than ending first: slurmd
            # refuses to launch again a batch job it saw finish before the requeue landed.
            for _ in $(seq 120); do
                [[ "$stop_signal" == TERM ]] && break
                sleep 1 &
                wait $! 2>/dev/null || true
            done
        else
            echo "run.sbatch: scontrol requeue failed; resubmit to resume" >&2
        fi
    fi
    echo "run.sbatch: $run_dir stopped at a checkpoint; the same command (or a requeue) resumes it (exit 75)"
    exit 75
fi
echo "run.sbatch: the head exited $rc" >&2
exit "$rc"
