#!/usr/bin/env bash
#SBATCH --job-name=sparkvla-eval-merge
#SBATCH --cpus-per-task=1
#SBATCH --time=00:15:00
#SBATCH --output=%x-%j.out
# The merge after an eval-array.sbatch array: OUT/shard-*-of-SHARDS into OUT/merged. It
# refuses shards run with different settings and a shard that is missing episodes, so a
# table it writes covers every episode the settings call for. Submit it to start after the
# array has succeeded (scripts/slurm/submit-eval.sh does):
#
#   sbatch --export=ALL --dependency=afterok:ARRAY_JOB_ID scripts/slurm/eval-merge.sbatch
#
# OUT and SHARDS as the array's (SHARDS: its task count). MERGE_ARGS: more `eval merge`
# arguments (e.g. --allow-partial). SPARKVLA_BIN: the binary (default: sparkvla on PATH).
set -euo pipefail
: "${OUT:?OUT names the evaluation folder}"
: "${SHARDS:?SHARDS is the task count of the array}"
inputs=()
for ((shard = 0; shard < SHARDS; shard++)); do
  inputs+=("$OUT/shard-$shard-of-$SHARDS")
done
read -r -a merge_args <<< "${MERGE_ARGS:-}"
exec "${SPARKVLA_BIN:-sparkvla}" eval merge --inputs "${inputs[@]}" --out "$OUT/merged" ${merge_args[@]+"${merge_args[@]}"}
