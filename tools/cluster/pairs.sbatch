#!/usr/bin/env bash
# Pair selection over every extraction shard (one task: retrieval compares all global descriptors).
# Submitted by tools/cluster/submit.sh, which sets the array, dependencies, CPUs, partition
# and log file; $1 is the run folder. HFMAP names the hfmap binary (default: hfmap on PATH).
# Inside an array job hfmap takes its shard from SLURM_ARRAY_TASK_ID / _MIN / _COUNT, and
# its threads from SLURM_CPUS_PER_TASK.
#SBATCH --job-name=hfmap-pairs
set -euo pipefail
exec "${HFMAP:-hfmap}" stage pairs --run "$1"
