#!/usr/bin/env bash
# Extraction of one shard of the references (an array task per shard).
# Submitted by tools/cluster/submit.sh, which sets the array, dependencies, CPUs, partition
# and log file; $1 is the run folder. HFMAP names the hfmap binary (default: hfmap on PATH).
# Inside an array job hfmap takes its shard from SLURM_ARRAY_TASK_ID / _MIN / _COUNT, and
# its threads from SLURM_CPUS_PER_TASK.
#SBATCH --job-name=hfmap-extract
set -euo pipefail
exec "${HFMAP:-hfmap}" stage extract --run "$1"
