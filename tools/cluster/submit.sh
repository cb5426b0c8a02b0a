#!/usr/bin/env bash
# Submits a sharded `hfmap build` to Slurm: the plan runs here (it checks every input at
# once), then four jobs, each waiting for the previous one to succeed (--dependency=afterok):
#
#   extract  array of --extract-shards tasks    tools/cluster/extract.sbatch
#   pairs    one task                           tools/cluster/pairs.sbatch
#   match    array of --match-shards tasks      tools/cluster/match.sbatch
#   reduce   one task                           tools/cluster/reduce.sbatch
#
#   tools/cluster/submit.sh [--wait] --run DIR [--extract-shards N] [--match-shards M] \
#       -- <hfmap build options, --out included>
#
# The run folder, the inputs, the output and the hfmap binary must be on storage every node
# sees, at the same paths. Resubmitting the same command reruns only what is missing: the plan
# is kept and complete shards are skipped. With --wait the script returns when the reduce
# ends, with its status, and prints the jobs' states; logs are in DIR/logs/.
#
# Cluster settings, all optional (empty: the cluster's defaults):
#   HFMAP                 hfmap binary (default: hfmap on PATH)
#   HFMAP_PARTITION       partition of every job          HFMAP_ACCOUNT   account
#   HFMAP_TIME            time limit of every job (e.g. 02:00:00)
#   HFMAP_EXTRACT_CPUS, HFMAP_PAIRS_CPUS, HFMAP_MATCH_CPUS, HFMAP_REDUCE_CPUS
#                         CPUs per task of each stage (default 1, 1, 1, 2)
#   HFMAP_REDUCE_MEM      memory of the reduce (e.g. 64G; see BENCHMARKS.md for its size)
#   HFMAP_SBATCH_ARGS     further sbatch options for every job (word-split)
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
log() { printf '[submit] %s\n' "$*" >&2; }

wait=0 run="" extract_shards=1 match_shards=1
while [ $# -gt 0 ]; do
  case "$1" in
    --wait) wait=1; shift ;;
    --run) run=$2; shift 2 ;;
    --extract-shards) extract_shards=$2; shift 2 ;;
    --match-shards) match_shards=$2; shift 2 ;;
    --) shift; break ;;
    *) log "unknown option $1 (build options go after --)"; exit 2 ;;
  esac
done
[ -n "$run" ] || { log "--run DIR is required"; exit 2; }
hfmap=${HFMAP:-hfmap}
command -v "$hfmap" >/dev/null || { log "hfmap binary $hfmap not found (set HFMAP)"; exit 1; }
export HFMAP=$hfmap

"$hfmap" stage plan --run "$run" --extract-shards "$extract_shards" \
  --match-shards "$match_shards" "$@"
run=$(cd "$run" && pwd)
mkdir -p "$run/logs"

common=(--parsable --kill-on-invalid-dep=yes)
[ -n "${HFMAP_PARTITION:-}" ] && common+=(--partition="$HFMAP_PARTITION")
[ -n "${HFMAP_ACCOUNT:-}" ] && common+=(--account="$HFMAP_ACCOUNT")
[ -n "${HFMAP_TIME:-}" ] && common+=(--time="$HFMAP_TIME")
# shellcheck disable=SC2206 # word splitting is the point
[ -n "${HFMAP_SBATCH_ARGS:-}" ] && common+=(${HFMAP_SBATCH_ARGS})

submit() { sbatch "${common[@]}" "$@" | cut -d ';' -f 1; }

extract=$(submit --array="0-$((extract_shards - 1))" --cpus-per-task="${HFMAP_EXTRACT_CPUS:-1}" \
  --output="$run/logs/%x-%A_%a.out" "$here/extract.sbatch" "$run")
pairs=$(submit --dependency="afterok:$extract" --cpus-per-task="${HFMAP_PAIRS_CPUS:-1}" \
  --output="$run/logs/%x-%j.out" "$here/pairs.sbatch" "$run")
match=$(submit --dependency="afterok:$pairs" --array="0-$((match_shards - 1))" \
  --cpus-per-task="${HFMAP_MATCH_CPUS:-1}" --output="$run/logs/%x-%A_%a.out" \
  "$here/match.sbatch" "$run")
reduce_args=(--dependency="afterok:$match" --cpus-per-task="${HFMAP_REDUCE_CPUS:-2}"
  --output="$run/logs/%x-%j.out")
[ -n "${HFMAP_REDUCE_MEM:-}" ] && reduce_args+=(--mem="$HFMAP_REDUCE_MEM")
log "jobs: extract $extract (${extract_shards} tasks), pairs $pairs, match $match (${match_shards} tasks), reduce $(
  [ "$wait" = 1 ] && echo "(waited for)" || echo "below")"
if [ "$wait" = 0 ]; then
  reduce=$(submit "${reduce_args[@]}" "$here/reduce.sbatch" "$run")
  printf '%s %s %s %s\n' "$extract" "$pairs" "$match" "$reduce"
  exit 0
fi
status=0
sbatch "${common[@]}" --wait "${reduce_args[@]}" "$here/reduce.sbatch" "$run" >/dev/null || status=$?
for job in "$extract" "$pairs" "$match"; do
  scontrol -o show job "$job" 2>/dev/null | sed -n 's/.*JobId=\([0-9]*\).*ArrayTaskId=\([^ ]*\).*JobName=\([^ ]*\).*JobState=\([^ ]*\).*/\3 \1_\2 \4/p; t; s/.*JobId=\([0-9]*\).*JobName=\([^ ]*\).*JobState=\([^ ]*\).*/\2 \1 \3/p' >&2 || true
done
if [ "$status" != 0 ]; then
  log "the reduce did not succeed (status $status); logs: $run/logs/"
  exit 1
fi
log "done: the map is the plan's --out (see $run/run.toml); logs in $run/logs/"
