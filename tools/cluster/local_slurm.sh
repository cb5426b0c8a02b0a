#!/usr/bin/env bash
# A one-node Slurm cluster on this machine, from Debian's packages (slurm-wlm, munge): munged,
# slurmctld and slurmd on localhost, everything (keys, sockets, state, logs, slurm.conf) under
# one state folder, so it needs no system configuration and leaves none behind.
#
#   tools/cluster/local_slurm.sh start [STATE_DIR]   # prints: export SLURM_CONF=...
#   tools/cluster/local_slurm.sh stop  [STATE_DIR]
#
# STATE_DIR defaults to build/slurm. The node is this machine as `slurmd -C` reports it (its
# real CPU count and memory). HFLOC_SLURM_PORT (default 16817) is slurmctld's port, slurmd
# takes the next one: two clusters on one machine need two ports. Clients (sbatch, squeue)
# find the cluster through SLURM_CONF.
set -euo pipefail
root=$(cd "$(dirname "$0")/../.." && pwd)
command=${1:-}
state=${2:-$root/build/slurm}
port=${HFLOC_SLURM_PORT:-16817}

log() { printf '[local_slurm] %s\n' "$*" >&2; }

for tool in munged slurmctld slurmd sbatch squeue scontrol; do
  command -v "$tool" >/dev/null || {
    log "$tool not found: install Debian's slurm-wlm and munge (bash tools/setup.sh --tests)"
    exit 1
  }
done

# Ends a daemon by the pid its own pid file records, waiting for it to go.
stop_pid_file() {
  local file=$1 pid
  [ -s "$file" ] || return 0
  pid=$(cat "$file")
  if kill -0 "$pid" 2>/dev/null; then
    kill "$pid" 2>/dev/null || true
    for _ in $(seq 50); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
  fi
  rm -f "$file"
}

stop() {
  stop_pid_file "$state/slurmd.pid"
  stop_pid_file "$state/slurmctld.pid"
  stop_pid_file "$state/munged.pid"
  log "stopped the cluster of $state"
}

start() {
  mkdir -p "$state/ctld" "$state/spool" "$state/munge"
  state=$(cd "$state" && pwd)
  chmod 700 "$state/munge"
  if [ -s "$state/slurmctld.pid" ] && kill -0 "$(cat "$state/slurmctld.pid")" 2>/dev/null; then
    log "already running ($state)"
    printf 'export SLURM_CONF=%s\n' "$state/slurm.conf"
    return
  fi
  # munge: a key of this cluster's own, its socket in the state folder.
  if [ ! -s "$state/munge/munge.key" ]; then
    dd if=/dev/urandom of="$state/munge/munge.key" bs=1024 count=1 status=none
    chmod 400 "$state/munge/munge.key"
  fi
  munged --force --socket="$state/munge/socket" --key-file="$state/munge/munge.key" \
    --pid-file="$state/munged.pid" --log-file="$state/munged.log" \
    --seed-file="$state/munge/seed"

  local node host
  node=$(slurmd -C | head -n 1)   # NodeName=<host> CPUs=... RealMemory=...
  host=$(sed -n 's/^NodeName=\([^ ]*\).*/\1/p' <<<"$node")
  cat >"$state/slurm.conf" <<CONF
# Written by tools/cluster/local_slurm.sh: a one-node cluster on $host.
ClusterName=hfloc
SlurmctldHost=$host(127.0.0.1)
SlurmctldPort=$port
SlurmdPort=$((port + 1))
SlurmUser=$(id -un)
AuthType=auth/munge
AuthInfo=socket=$state/munge/socket
CredType=cred/munge
StateSaveLocation=$state/ctld
SlurmdSpoolDir=$state/spool
SlurmctldPidFile=$state/slurmctld.pid
SlurmdPidFile=$state/slurmd.pid
SlurmctldLogFile=$state/slurmctld.log
SlurmdLogFile=$state/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
MpiDefault=none
SwitchType=switch/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
SchedulerType=sched/backfill
# Dependent jobs start within seconds, not at the default minute-long scheduling pass.
SchedulerParameters=sched_interval=2,bf_interval=2
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
ReturnToService=2
SlurmctldTimeout=30
SlurmdTimeout=30
MinJobAge=600
KillWait=5
$node NodeAddr=127.0.0.1 State=UNKNOWN
PartitionName=local Nodes=$host Default=YES MaxTime=INFINITE State=UP
CONF
  export SLURM_CONF=$state/slurm.conf
  slurmctld -c -f "$SLURM_CONF"
  slurmd -f "$SLURM_CONF"
  # Ready when the node takes jobs.
  local node_state=""
  for _ in $(seq 120); do
    node_state=$(sinfo -h -n "$host" -o %T 2>/dev/null || true)
    case "$node_state" in idle*|mixed*|allocated*) break ;; esac
    sleep 0.5
  done
  case "$node_state" in
    idle*|mixed*|allocated*) ;;
    *)
      log "the node did not come up (state: ${node_state:-none}); logs:"
      tail -n 20 "$state/slurmctld.log" "$state/slurmd.log" >&2 || true
      stop
      exit 1
      ;;
  esac
  log "cluster up: node $host ($(sed -n 's/.*CPUs=\([0-9]*\).*RealMemory=\([0-9]*\).*/\1 CPUs, \2 MB/p' <<<"$node")), port $port, state $state"
  printf 'export SLURM_CONF=%s\n' "$SLURM_CONF"
}

case "$command" in
  start) start ;;
  stop) stop ;;
  *) log "usage: $0 start|stop [STATE_DIR]"; exit 2 ;;
esac
