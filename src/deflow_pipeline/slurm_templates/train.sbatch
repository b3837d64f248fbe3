#!/bin/bash
# deflow-pipeline train: one job, {{nodes}} node(s) x {{tasks_per_node}} task(s); each SLURM task is one DDP rank.
# Preemption or the time limit: SLURM sends USR1 {{signal_seconds}} s ahead (or SIGTERM), every rank saves
# checkpoints/last.pt and exits 75, and this script requeues the job, which resumes from that checkpoint.
#SBATCH --job-name={{job_name}}
#SBATCH --output={{log_dir}}/%x-%j.out
#SBATCH --open-mode=append
#SBATCH --requeue
#SBATCH --signal=USR1@{{signal_seconds}}
{{sbatch_options}}
set -uo pipefail
{{setup}}
cd {{workdir}}
export HDF5_USE_FILE_LOCKING=FALSE
# torch and BLAS otherwise start a thread per core of the node, beyond what the job was given (unless set).
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-${SLURM_CPUS_PER_TASK:-1}}"
export MASTER_ADDR=$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n 1)
export MASTER_PORT=$(( 29500 + SLURM_JOB_ID % 1000 ))
# --wait: every rank stops at the same step (the stop flag is all-reduced) and exits 75 within seconds; a
# rank that crashed takes the others down after 120 s. srun then exits with the highest task exit code.
srun --wait=120{{srun_options}} {{command}}
code=$?
if [ "$code" -eq 75 ]; then
  echo "train: stopped by a signal with a checkpoint saved; requeueing job $SLURM_JOB_ID to resume"
  scontrol requeue "$SLURM_JOB_ID"
fi
exit "$code"
