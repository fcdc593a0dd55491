#!/usr/bin/env bash
# Submits a sharded `eval sim` to Slurm: an array of SHARDS tasks (eval-array.sbatch) and the
# merge that starts once every task has succeeded (eval-merge.sbatch). The table lands in
# OUT/merged/report.md.
#
#   scripts/slurm/submit-eval.sh SHARDS OUT EVAL_SIM_ARGS…   [sbatch options in SBATCH_ARGS]
#   scripts/slurm/submit-eval.sh 8 runs/eval/selector --policy runs/policy --conditions all --cases 10
#
# A task that fails leaves the merge waiting (its dependency unmet): rerun that task (its
# shard resumes), then submit eval-merge.sbatch again, or cancel the merge.
set -euo pipefail
if (($# < 2)); then
  sed -n '2,9p' "$0" >&2
  exit 2
fi
here=$(cd "$(dirname "$0")" && pwd)
export SHARDS=$1 OUT=$2
shift 2
export EVAL_ARGS="$*"
read -r -a sbatch_args <<< "${SBATCH_ARGS:-}"
array=$(sbatch --parsable --export=ALL ${sbatch_args[@]+"${sbatch_args[@]}"} --array="0-$((SHARDS - 1))" "$here/eval-array.sbatch")
array=${array%%;*}
merge=$(sbatch --parsable --export=ALL ${sbatch_args[@]+"${sbatch_args[@]}"} --dependency="afterok:$array" "$here/eval-merge.sbatch")
echo "submitted the array $array ($SHARDS shards into $OUT) and its merge ${merge%%;*} (into $OUT/merged)"
