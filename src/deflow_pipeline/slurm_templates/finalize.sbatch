#!/bin/bash
# deflow-pipeline {{stage}}: after every shard succeeded (afterok), merge what they wrote into the complete
# artifact (index, manifest, submission archive or report); fails unless every log is done.
#SBATCH --job-name={{job_name}}-finalize
#SBATCH --output={{log_dir}}/%x-%j.out
{{sbatch_options}}
set -euo pipefail
{{setup}}
cd {{workdir}}
export HDF5_USE_FILE_LOCKING=FALSE
# torch and BLAS otherwise start a thread per core of the node, beyond what the job was given (unless set).
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-${SLURM_CPUS_PER_TASK:-1}}"
{{command}} --finalize
