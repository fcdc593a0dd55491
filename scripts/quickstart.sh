#!/usr/bin/env bash
# The whole mini pipeline on a fresh machine: MuJoCo set-up → collect demonstrations and
# rollouts in the robocerebra-mini suite → priority labels → pretrain, then train the mini
# planner and selector, and the stop-head baseline on the same planner → closed-loop
# evaluation on all six conditions (the selector and the stop heads with their trained
# planner and with the oracle's commands), with the baselines on the same held-out cases →
# one report. Everything lands in runs/quickstart (override with RUN=DIR;
# CASES=N sets the held-out cases per condition).
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
run=${RUN:-runs/quickstart}
cases=${CASES:-4}
started=$(date +%s)
elapsed() { echo "[$(( $(date +%s) - started )) s] $*"; }

bash scripts/setup.sh
cargo build --release --quiet
bin=${CARGO_TARGET_DIR:-target}/release/sparkvla
rm -rf "$run"
mkdir -p "$run"
elapsed "collecting"
# 240 + 240 training episodes: the planner copies the instruction's names into its commands
# and reads the scene only with this much. Its greedy commands on val: 96.4 % exact after
# 500–800 steps, against 89.3 % from 120 + 120 (on the same pretrained weights), where it
# had learnt its training segments by heart (training loss 0.003) by step 600; 61 % from
# 40 + 40. With chance 0.3 each, an episode starts
# after its first subtask (as under Dyn. Obs., where the planner otherwise writes the second
# command first) and has objects moved under it (as under Dyn. Rand.): selector SR on val
# 68.3 → 78.3 % with the oracle's commands, 50.0 → 55.0 % with the trained planner.
"$bin" collect --split train --kind demo --episodes 240 --perturbed 0.3 --out "$run/demos"
"$bin" collect --split train --kind rollout --episodes 240 --perturbed 0.3 --out "$run/rollouts"
"$bin" collect --split val --kind demo --episodes 8 --out "$run/demos-val"
"$bin" collect --split val --kind rollout --episodes 8 --out "$run/rollouts-val"
# The suite's labels keep 20 decision frames after a boundary, not the paper's 80, and jitter
# no boundary (both chosen on val; configs/labels.robocerebra-mini.toml says why).
"$bin" labels build --dataset "$run/demos" --dataset "$run/rollouts" --out "$run/labels" \
    --config configs/labels.robocerebra-mini.toml
"$bin" labels build --dataset "$run/demos-val" --dataset "$run/rollouts-val" --out "$run/labels-val" \
    --config configs/labels.robocerebra-mini.toml
elapsed "pretraining, then training the planner"
# The suite records simulator state, so the pretraining also regresses it (an auxiliary
# target; the policy never reads it): held-out planner exact match 58 % against 43 % without.
# 900 pretraining steps, not 300: the planner then sees whether the fetched object lies in
# the opened drawer (14 → 3 wrong of the val cases' drawer decisions). README: "Pretraining
# longer, mixed chunks". The planner phase regresses the simulator state at each segment's
# onset from the state that decides the command's first word: its greedy commands on the
# onsets of 80 val demonstrations, 89.2 / 91.0 % exact without and 97.0 / 94.0 % with it
# (train.seed 7 / 8; README: "Reading the scene where the command is decided"). Validation
# and checkpoints every 500 steps, not 100 (here and for the selector below): at 100 the
# selector phases spent 5.5–8.5 % of their time between steps, the pretraining about 10 %.
"$bin" train --config configs/mini.toml --set data.labels="$run/labels" --set data.validation="$run/labels-val" \
    --set train.run_dir="$run/train" --set train.validate_every=500 --set train.checkpoint_every=500 \
    --set 'train.phases=["pretrain", "planner"]' \
    --set train.pretrain.environment_weight=1 \
    --set train.pretrain.steps=900 --set train.pretrain.warmup=90 \
    --set train.planner.steps=800 --set train.planner.warmup=80 --set train.planner.environment_weight=1
elapsed "training the selector and, beside it, the stop-head baseline on the same planner, labels and budget"
# The two runs side by side: one run keeps two cores busy only part of the time, so together
# they do 160–170 samples/s against 128–156 for one alone, and each trains the same weights as
# alone (README: "The selector and the stop head side by side"). Their output goes to a log
# each, printed when both are done. Both score recorded and proposed chunks at even odds: on
# recorded chunks alone the selector learns that the next subtask's motion means STOP, never
# shown in the loop, and keeps going after goals (closed-loop stop accuracy 55 → 93 % on val;
# README: "Pretraining longer, mixed chunks"). Both train their copy of the vision tower
# (configs/mini.toml says why). They take 2,000 steps each: on val the selector's SR was
# 65.0 / 79.6 % (its planner / the oracle's commands) after 2,000 against 61.2 / 75.8 % after
# 3,000, for a third less time (README: "Fewer selector steps, a surer STOP").
selector_args=(--config configs/mini.toml --set data.labels="$run/labels" --set data.validation="$run/labels-val"
  --set train.validate_every=500 --set train.checkpoint_every=500
  --set 'train.phases=["selector"]' --set train.selector.planner="$run/train/planner"
  --set train.selector.steps=2000 --set train.selector.warmup=200 --set train.selector.chunk=mixed)
trap 'kill $(jobs -p) 2> /dev/null || true' EXIT
# The trained selector, then its portable policy bundle (the evaluations below run from it)
# and its offline evaluation.
(
  "$bin" train "${selector_args[@]}" --set train.run_dir="$run/train-selector" &&
    "$bin" export --checkpoint "$run/train-selector" --out "$run/policy" &&
    "$bin" eval offline --policy "$run/policy" --labels "$run/labels-val" --out "$run/eval/offline"
) > "$run/train-selector.log" 2>&1 &
selector_job=$!
"$bin" train "${selector_args[@]}" --set train.run_dir="$run/train-stop-head" \
    --set train.selector.objective=stop-head > "$run/train-stop-head.log" 2>&1 &
stop_head_job=$!
selector_status=0
stop_head_status=0
wait "$selector_job" || selector_status=$?
wait "$stop_head_job" || stop_head_status=$?
cat "$run/train-selector.log" "$run/train-stop-head.log"
if [ "$selector_status" -ne 0 ] || [ "$stop_head_status" -ne 0 ]; then
  echo "quickstart: the selector (exit $selector_status, $run/train-selector.log) or the stop head (exit $stop_head_status, $run/train-stop-head.log) failed" >&2
  exit 1
fi
elapsed "closed-loop evaluation"
"$bin" eval sim --policy "$run/policy" --conditions all --cases "$cases" --out "$run/eval/selector"
"$bin" eval sim --policy "$run/policy" --planner oracle --conditions all --cases "$cases" \
    --out "$run/eval/selector-oracle-planner" > /dev/null
inputs=("$run/eval/selector" "$run/eval/selector-oracle-planner")
for n in 10 25 50; do
  "$bin" eval sim --baseline "fixed-$n-stop-head" --checkpoint "$run/train-stop-head" --conditions all \
      --cases "$cases" --out "$run/eval/fixed-$n-stop-head" > /dev/null
  "$bin" eval sim --baseline "fixed-$n-stop-head" --checkpoint "$run/train-stop-head" --planner oracle \
      --conditions all --cases "$cases" --out "$run/eval/fixed-$n-stop-head-oracle-planner" > /dev/null
  inputs+=("$run/eval/fixed-$n-stop-head" "$run/eval/fixed-$n-stop-head-oracle-planner")
done
for baseline in fixed-10-oracle fixed-25-oracle fixed-50-oracle expert; do
  "$bin" eval sim --baseline "$baseline" --conditions all --cases "$cases" --out "$run/eval/$baseline" > /dev/null
  inputs+=("$run/eval/$baseline")
done
"$bin" eval merge --out "$run/eval/all" --inputs "${inputs[@]}"
"$bin" bench rollout --policy "$run/policy"
elapsed "done: the comparison is in $run/eval/all/report.md"
