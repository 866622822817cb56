#!/usr/bin/env bash
# A real one-node Slurm cluster for the Slurm tests: munged, slurmctld and slurmd on this
# machine, from Debian's slurm-wlm and munge packages (.ci/run installs them), each with its
# own key, sockets, spool and ports under DIR, so that nothing of the machine's own setup (an
# /etc/slurm, a running munged) is read or touched. Root only (slurmd runs jobs as their user).
#
#   tests/slurm-cluster.sh up DIR     # start; prints `export SLURM_CONF=DIR/slurm.conf`
#   tests/slurm-cluster.sh down DIR   # stop the daemons (and every job of the cluster)
#
# Its addresses: the node is this host under its short hostname, at $SLURM_NODE_ADDR [default
# 127.0.0.1]; slurmctld and slurmd listen on ports chosen at `up`. The tests run it inside a
# network-namespace host of tests/netns-hosts.sh, at that host's address.
set -euo pipefail

die() { echo "slurm-cluster: $*" >&2; exit 1; }

cmd="${1:-}"
dir="${2:-}"
[[ -n "$cmd" && -n "$dir" ]] || die "usage: $0 up|down DIR"

free_port() {
    python3 -c 'import socket, sys; s = socket.socket(); s.bind((sys.argv[1], 0)); print(s.getsockname()[1])' "$addr"
}

stop_pidfile() {
    local f="$1"
    [[ -f "$f" ]] || return 0
    local pid
    pid="$(cat "$f")"
    kill "$pid" 2>/dev/null || true
    for _ in $(seq 50); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
    kill -9 "$pid" 2>/dev/null || true
    rm -f "$f"
}

case "$cmd" in
up)
    [[ "$(id -u)" == 0 ]] || die "needs root (slurmd starts jobs as their user)"
    for b in munged slurmctld slurmd sbatch; do
        command -v "$b" >/dev/null || die "$b missing: apt-get install slurm-wlm munge"
    done
    # slurmd loads its cgroup plugin even under proctrack/linuxproc and task/none, and a network
    # namespace's fresh /sys (ip netns exec mounts one) has no cgroup filesystem: with
    # SLURM_MOUNT_CGROUP=1 (the tests, inside a namespace host's own mount namespace) mount one.
    # The same layout as this process's cgroups (/proc/self/cgroup), since slurmd refuses a mix:
    # the unified cgroup2 alone, or a tmpfs with one cgroup v1 hierarchy per line.
    if [[ "${SLURM_MOUNT_CGROUP:-0}" == 1 ]] && ! mountpoint -q /sys/fs/cgroup; then
        mkdir -p /sys/fs/cgroup
        if ! grep -qv '^0::' /proc/self/cgroup; then
            mount -t cgroup2 none /sys/fs/cgroup || die "cannot mount cgroup2 on /sys/fs/cgroup"
        else
            mount -t tmpfs -o mode=755 cgroup /sys/fs/cgroup || die "cannot mount a tmpfs on /sys/fs/cgroup"
            while IFS=: read -r _ ctrl _; do
                case "$ctrl" in
                "") mkdir -p /sys/fs/cgroup/unified; mount -t cgroup2 none /sys/fs/cgroup/unified ;;
                name=*) mkdir -p "/sys/fs/cgroup/${ctrl#name=}"; mount -t cgroup -o "none,$ctrl" cgroup "/sys/fs/cgroup/${ctrl#name=}" ;;
                *) mkdir -p "/sys/fs/cgroup/$ctrl"; mount -t cgroup -o "$ctrl" cgroup "/sys/fs/cgroup/$ctrl" ;;
                esac || die "cannot mount the cgroup hierarchy '$ctrl' on /sys/fs/cgroup"
            done < /proc/self/cgroup
        fi
    fi
    mkdir -p "$dir"/{munge,state,spool,log}
    dir="$(cd "$dir" && pwd)"
    chmod 700 "$dir/munge"
    if [[ ! -f "$dir/munge/munge.key" ]]; then
        head -c 1024 /dev/urandom > "$dir/munge/munge.key"
        chmod 400 "$dir/munge/munge.key"
    fi
    munged --key-file="$dir/munge/munge.key" --socket="$dir/munge/munge.socket" \
        --pid-file="$dir/munge/munged.pid" --log-file="$dir/log/munged.log" \
        --seed-file="$dir/munge/munged.seed" --origin="${SLURM_NODE_ADDR:-127.0.0.1}" --force \
        || die "munged did not start ($dir/log/munged.log)"
    node="$(hostname -s)"
    addr="${SLURM_NODE_ADDR:-127.0.0.1}"
    cpus="$(nproc)"
    mem_mb=$(( $(awk '/MemTotal/ {print $2}' /proc/meminfo) / 1024 / 2 ))
    cat > "$dir/slurm.conf" <<EOF
# Written by tests/slurm-cluster.sh: a one-node test cluster under $dir.
ClusterName=hdcatest
SlurmctldHost=$node($addr)
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket=$dir/munge/munge.socket
SlurmctldPort=$(free_port)
SlurmdPort=$(free_port)
StateSaveLocation=$dir/state
SlurmdSpoolDir=$dir/spool
SlurmctldPidFile=$dir/slurmctld.pid
SlurmdPidFile=$dir/slurmd.pid
SlurmctldLogFile=$dir/log/slurmctld.log
SlurmdLogFile=$dir/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
MpiDefault=none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
ReturnToService=2
JobRequeue=1
# Quick turns for a test: a killed job's processes get 10 s between SIGTERM and SIGKILL.
KillWait=10
MinJobAge=600
SchedulerParameters=defer_batch=0
SchedulerTimeSlice=5
NodeName=$node NodeAddr=$addr CPUs=$cpus RealMemory=$mem_mb State=UNKNOWN
PartitionName=test Nodes=ALL Default=YES MaxTime=INFINITE State=UP OverSubscribe=NO
EOF
    export SLURM_CONF="$dir/slurm.conf"
    slurmctld -i || die "slurmctld did not start ($dir/log/slurmctld.log)"
    slurmd || die "slurmd did not start ($dir/log/slurmd.log)"
    for _ in $(seq 100); do
        state="$(sinfo -h -n "$node" -o %T 2>/dev/null || true)"
        [[ "$state" == idle* ]] && break
        sleep 0.2
    done
    [[ "$state" == idle* ]] || die "the node did not come up (state ${state:-none}; $dir/log/)"
    echo "export SLURM_CONF=$dir/slurm.conf"
    ;;
down)
    dir="$(cd "$dir" && pwd)"
    if [[ -f "$dir/slurm.conf" ]]; then
        SLURM_CONF="$dir/slurm.conf" scancel --full --quiet --user=root 2>/dev/null || true
    fi
    stop_pidfile "$dir/slurmd.pid"
    stop_pidfile "$dir/slurmctld.pid"
    stop_pidfile "$dir/munge/munged.pid"
    ;;
*)
    die "usage: $0 up|down DIR"
    ;;
esac
