#!/usr/bin/env bash
#SBATCH --job-name=sparkvla-eval
#SBATCH --cpus-per-task=8
#SBATCH --time=04:00:00
#SBATCH --output=%x-%A_%a.out
# One shard of an `eval sim` per task of a Slurm array: task i of n runs every n-th episode
# from i into OUT/shard-i-of-n, so the shards share nothing but the bundle they read. A
# requeued or rerun task resumes its shard. Submit it with its merge through
# scripts/slurm/submit-eval.sh, or by hand:
#
#   export OUT=runs/eval/selector EVAL_ARGS="--policy runs/policy --conditions all --cases 10"
#   sbatch --export=ALL --array=0-7 scripts/slurm/eval-array.sbatch
#
# OUT: the evaluation folder. EVAL_ARGS: the `eval sim` arguments besides --shard, --out and
# --workers (which follows --cpus-per-task). SPARKVLA_BIN: the binary (default: sparkvla on
# PATH).
set -euo pipefail
: "${OUT:?OUT names the evaluation folder}"
: "${SLURM_ARRAY_TASK_ID:?submit this as an array job (sbatch --array=0-N)}"
: "${SLURM_ARRAY_TASK_COUNT:?submit this as an array job (sbatch --array=0-N)}"
shard=$SLURM_ARRAY_TASK_ID
shards=$SLURM_ARRAY_TASK_COUNT
if ((shard >= shards)); then
  echo "task $shard of $shards: the array must be numbered 0 to $((shards - 1)) (sbatch --array=0-$((shards - 1)))" >&2
  exit 2
fi
read -r -a eval_args <<< "${EVAL_ARGS:-}"
exec "${SPARKVLA_BIN:-sparkvla}" eval sim ${eval_args[@]+"${eval_args[@]}"} --shard "$shard/$shards" \
  --workers "${SLURM_CPUS_PER_TASK:-1}" --out "$OUT/shard-$shard-of-$shards"
