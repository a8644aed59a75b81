#!/bin/bash
# The pseudo-label job as a Slurm array: one task per shard, each labelling the frames whose id
# hashes to its index (anyd reads SLURM_ARRAY_TASK_ID of SLURM_ARRAY_TASK_COUNT) into a directory
# of its own, OUT/shard-INDEX, on a file system every node sees.
#
#   sbatch --array=0-7 deploy/slurm/pseudolabel.sbatch POOL.jsonl OUT [more `anyd pseudolabel run` flags]
#   anyd pseudolabel merge --out OUT/merged OUT/shard-*     # once every task has finished
#
# A task that was killed resumes its shard when run again, either requeued (`scontrol requeue
# JOB_INDEX`) or resubmitted by its index alone (`sbatch --array=5 deploy/slurm/pseudolabel.sbatch
# POOL.jsonl OUT`): the shard directory records which shard of how many it is. Frames that fail
# (listed with why in failed.jsonl) do not fail the task (--failed-frames-ok), so Slurm does not
# retry a finished shard. `anyd` and ONNX Runtime (ORT_DYLIB_PATH) are taken from the submitting
# shell's environment (sbatch exports it); ANYD overrides the program.
#SBATCH --job-name=anyd-pseudolabel
#SBATCH --cpus-per-task=2
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --output=anyd-pseudolabel-%A_%a.log
set -euo pipefail
if [ $# -lt 2 ]; then
  echo "usage: sbatch --array=0-N deploy/slurm/pseudolabel.sbatch POOL.jsonl OUT [anyd pseudolabel run flags]" >&2
  exit 2
fi
pool=$1
out=$2
shift 2
: "${SLURM_ARRAY_TASK_ID:?submit this script as an array job: sbatch --array=0-N}"
mkdir -p "$out"
# --threads: the decode threads on the CPUs Slurm gave the task, not on every CPU of the node.
exec "${ANYD:-anyd}" pseudolabel run --manifest "$pool" --out "$out/shard-$SLURM_ARRAY_TASK_ID" \
  --threads "${SLURM_CPUS_PER_TASK:-1}" --progress log --failed-frames-ok "$@"
