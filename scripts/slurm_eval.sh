#!/usr/bin/env bash
# One shard of an evaluation per Slurm array task:
#   sbatch --array=0-7 scripts/slurm_eval.sh --method frontier --dataset procgen-small --split test
# then, when every task has finished:
#   cargo xtask merge runs/eval-sharded/shard-* --out runs/eval-sharded
# Arguments are passed to `cargo xtask eval` (anything but --shard and --out).
# OUT sets the folder (default runs/eval-sharded); XTASK the command that
# runs the runner (default `cargo xtask`; a built binary saves each task the
# build check: XTASK=target/release/xtask).
#SBATCH --job-name=lexo-eval
#SBATCH --cpus-per-task=2
#SBATCH --time=02:00:00
set -euo pipefail
: "${SLURM_ARRAY_TASK_ID:?run as a job array: sbatch --array=0-N-1 $0 ...}"
n="${SLURM_ARRAY_TASK_COUNT:?SLURM_ARRAY_TASK_COUNT is not set}"
out="${OUT:-runs/eval-sharded}"
read -r -a xtask <<< "${XTASK:-cargo xtask}"
exec "${xtask[@]}" eval --shard "$SLURM_ARRAY_TASK_ID/$n" --out "$out/shard-$SLURM_ARRAY_TASK_ID" --quiet "$@"
