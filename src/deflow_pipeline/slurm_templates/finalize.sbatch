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
{{command}} --finalize
