#!/usr/bin/env bash
# The reduce: tracks, triangulation, the map and its build report (one task; see BENCHMARKS.md for its memory).
# Submitted by tools/cluster/submit.sh, which sets the array, dependencies, CPUs, partition
# and log file; $1 is the run folder. HFMAP names the hfmap binary (default: hfmap on PATH).
# Inside an array job hfmap takes its shard from SLURM_ARRAY_TASK_ID / _MIN / _COUNT, and
# its threads from SLURM_CPUS_PER_TASK.
#SBATCH --job-name=hfmap-reduce
set -euo pipefail
exec "${HFMAP:-hfmap}" stage reduce --run "$1"
