#!/bin/bash
# deflow-pipeline {{stage}}: one array task per shard of the logs (written by `deflow-pipeline submit`).
# The shard count is fixed ({{shards}}), so a re-submission of some shards still splits the logs the same way.
#SBATCH --job-name={{job_name}}
#SBATCH --array={{array}}
#SBATCH --output={{log_dir}}/%x-%A_%a.out
{{sbatch_options}}
set -euo pipefail
{{setup}}
cd {{workdir}}
export HDF5_USE_FILE_LOCKING=FALSE
# torch and BLAS otherwise start a thread per core of the node, beyond what the job was given (unless set).
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-${SLURM_CPUS_PER_TASK:-1}}"
{{command}} --shard "${SLURM_ARRAY_TASK_ID}/{{shards}}"
