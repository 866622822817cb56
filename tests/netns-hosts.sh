#!/usr/bin/env bash
# Isolated "hosts" on one Linux machine, for the multi-host tests (crates/hdca-cli/tests/it/remote.rs).
# Each host has its own network namespace (a veth into a bridge that only these hosts share,
# address $HF_NET.N/24 inside the namespace), its own PID namespace (an init whose death takes
# every process of the host with it), and its own mount and IPC namespaces with a private tmpfs
# on /dev/shm and /tmp (iceoryx2's segments and service files). No address outside these
# namespaces is ever used. Needs root.
#
#   HF_NS=pfx HF_HOSTS="a b" tests/netns-hosts.sh up
#   tests/netns-hosts.sh on HOST CMD...     run CMD inside HOST (its net, mount, PID, IPC, UTS)
#   tests/netns-hosts.sh ip HOST            HOST's address
#   tests/netns-hosts.sh fault KIND HOST    down | drop | loss PCT | freeze | crash
#   tests/netns-hosts.sh heal HOST
#   tests/netns-hosts.sh procs HOST         pids of HOST's processes other than its init
#   tests/netns-hosts.sh down
set -euo pipefail
P=${HF_NS:-hft}                 # name prefix: short (veth names have at most 15 characters)
# The repository, when it lies under /tmp (a clone there, as CI may make): each host's private
# /tmp would hide it, so it is bound back in at the same path, and nothing else of /tmp is.
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
KEEP=""; case $ROOT in /tmp/*) KEEP=$ROOT ;; esac
HOSTS=(${HF_HOSTS:-a b})
NET=${HF_NET:-10.200.0}
RUN=/run/hdca-netns-$P
ip_of() { local i=0; for h in "${HOSTS[@]}"; do i=$((i+1)); [[ $h == "$1" ]] && { echo "$NET.$i"; return; }; done; return 1; }
init_pid() { awk '{print $1}' "/proc/$(cat "$RUN/$1.unshare")/task/$(cat "$RUN/$1.unshare")/children"; }
case ${1:-} in
up)
  mkdir -p "$RUN"
  ip link add "${P}br" type bridge
  ip link set "${P}br" up
  for h in "${HOSTS[@]}"; do
    ip netns add "$P$h"
    ip link add "$P$h" type veth peer name "${P}${h}p"
    ip link set "$P$h" netns "$P$h"
    ip link set "${P}${h}p" master "${P}br" up
    ip -n "$P$h" addr add "$(ip_of "$h")/24" dev "$P$h"
    ip -n "$P$h" link set lo up
    ip -n "$P$h" link set "$P$h" up
    mkdir -p "$RUN/$h.keep"
    ip netns exec "$P$h" unshare --pid --mount --ipc --uts --fork --mount-proc --propagation private \
      sh -c 'set -e; hostname "$1"; mount -t tmpfs -o size=2g tmpfs /dev/shm
             if [ -n "$2" ]; then mount --bind "$2" "$3"; fi
             mount -t tmpfs tmpfs /tmp
             if [ -n "$2" ]; then mkdir -p "$2"; mount --bind "$3" "$2"; fi
             exec sleep infinity' sh "$h" "$KEEP" "$RUN/$h.keep" \
      </dev/null >/dev/null 2>&1 &
    echo $! > "$RUN/$h.unshare"
  done
  for h in "${HOSTS[@]}"; do                      # until each init runs
    for _ in $(seq 100); do [[ -n "$(init_pid "$h" 2>/dev/null)" ]] && break; sleep 0.05; done
  done ;;
ip) ip_of "$2" ;;
on) h=$2; shift 2; exec nsenter --target "$(init_pid "$h")" --net --mount --pid --ipc --uts -- "$@" ;;
procs) pgrep --ns "$(init_pid "$2")" --nslist pid | grep -vx "$(init_pid "$2")" || true ;;
fault)
  k=$2 h=$3 a=${4:-}
  case $k in
    down)   ip -n "$P$h" link set "$P$h" down ;;
    drop)   printf '%s\n' 'table inet chaos {' ' chain o { type filter hook output priority 0; policy drop; }' \
              ' chain i { type filter hook input priority 0; policy drop; }' '}' | ip netns exec "$P$h" nft -f - ;;
    loss)   printf '%s\n' 'table inet chaos {' " chain o { type filter hook output priority 0; numgen random mod 100 < ${a:-2} drop; }" '}' \
              | ip netns exec "$P$h" nft -f - ;;
    freeze) for p in $(pgrep --ns "$(init_pid "$h")" --nslist pid); do kill -STOP "$p"; done ;;
    crash)  kill -9 "$(init_pid "$h")" ;;
    *) echo "fault: down | drop | loss PCT | freeze | crash" >&2; exit 2 ;;
  esac ;;
heal)
  h=$2
  ip -n "$P$h" link set "$P$h" up
  ip netns exec "$P$h" nft delete table inet chaos 2>/dev/null || true
  for p in $(pgrep --ns "$(init_pid "$h")" --nslist pid 2>/dev/null); do kill -CONT "$p"; done ;;
down)
  for h in "${HOSTS[@]}"; do
    if [[ -f $RUN/$h.unshare ]]; then
      kill -9 "$(init_pid "$h" 2>/dev/null)" 2>/dev/null || true
      kill -9 "$(cat "$RUN/$h.unshare")" 2>/dev/null || true
    fi
    ip netns del "$P$h" 2>/dev/null || true
  done
  ip link del "${P}br" 2>/dev/null || true
  rm -rf "$RUN" ;;
*) sed -n '2,17p' "$0" >&2; exit 2 ;;
esac
