#!/usr/bin/env bash
# The mini pipeline on this machine, end to end, as far as the project goes today:
# synthetic annotated demonstrations and rollouts (training and held-out), plus a synthetic
# ROS 2 MCAP recording imported through a topic map → priority labels → a labelled sample →
# loader throughput → train the mini planner and selector → offline evaluation on the
# held-out labels. Everything lands in runs/mini (override with RUN=DIR).
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
run=${RUN:-runs/mini}
cargo build --release --quiet
bin=${CARGO_TARGET_DIR:-target}/release/sparkvla
rm -rf "$run"
mkdir -p "$run"
"$bin" dataset synth --out "$run/demos" --episodes 24 --kind demo --seed 1
"$bin" dataset synth --out "$run/rollouts" --episodes 40 --kind rollout --seed 2
"$bin" dataset synth --out "$run/demos-val" --episodes 8 --kind demo --seed 3
"$bin" dataset synth --out "$run/rollouts-val" --episodes 12 --kind rollout --seed 4
"$bin" dataset synth-mcap --out "$run/recording.mcap" --seconds 20
"$bin" import mcap --input "$run/recording.mcap" --map configs/mcap-map.synthetic.toml --out "$run/imported"
"$bin" labels build --dataset "$run/demos" --dataset "$run/rollouts" --out "$run/labels" --config configs/labels.toml
"$bin" labels build --dataset "$run/demos-val" --dataset "$run/rollouts-val" --out "$run/labels-val" --config configs/labels.toml
"$bin" labels build --dataset "$run/imported" --out "$run/labels-imported" --config configs/labels.toml
"$bin" labels show --labels "$run/labels" --sample 10
"$bin" bench loader --dataset "$run/rollouts" --samples 1000 --no-reference
start=$(date +%s)
# The synthetic frames show each subtask's progress plainly; the pretraining phase, which the
# robocerebra-mini quickstart needs, is left out here.
"$bin" train --config configs/mini.toml --set data.labels="$run/labels" --set data.validation="$run/labels-val" \
    --set train.run_dir="$run/train" --set 'train.phases=["planner", "selector"]'
echo "mini training (planner and selector) took $(( $(date +%s) - start )) s"
"$bin" eval offline --checkpoint "$run/train" --labels "$run/labels-val"
echo "pipeline finished: datasets, labels, the trained run and its offline report are in $run"
