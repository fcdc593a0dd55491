#!/usr/bin/env bash
# The fault campaign: each long command is killed (SIGKILL, or SIGTERM where it promises a
# clean stop) at random moments of its run, rerun or resumed, and its output compared with
# an uninterrupted run's; then a full disk and a read-only output. Prints one table row per
# case: trials, survivors, and trials that lost data (must be 0). Exits non-zero if any
# trial lost data.
#
#   bash scripts/faults.sh [TRIALS]      # TRIALS kills per command (default 20; CI runs 3)
#
# SPARKVLA_BIN names the binary (default target/release/sparkvla); FAULTS_SEED seeds the
# moments (default 1). The full-disk and read-only rows mount small tmpfs folders and are
# skipped, saying so, where this user may not mount.
set -euo pipefail
cd "$(dirname "$0")/.."
trials=${1:-20}
bin=$(realpath "${SPARKVLA_BIN:-target/release/sparkvla}")
RANDOM=${FAULTS_SEED:-1}
work=$(mktemp -d)
mounts=()
cleanup() {
  for m in ${mounts[@]+"${mounts[@]}"}; do umount "$m" 2> /dev/null || true; done
  rm -rf "$work"
}
trap cleanup EXIT
rows=()
lost_total=0

# Runs "$@" in the background, kills it with signal $1 after a random fraction of $2 seconds,
# waits for it. Its output goes to $work/last.log, its exit status to $last_status.
last_status=0
kill_at_random() {
  local signal=$1 span=$2
  shift 2
  # Drawn here: $RANDOM inside a command substitution is a subshell's, reseeded each time.
  local draw=$RANDOM delay
  delay=$(awk -v r="$draw" -v s="$span" 'BEGIN { printf "%.3f", s * r / 32768 }')
  "$@" > "$work/last.log" 2>&1 &
  local pid=$!
  sleep "$delay"
  kill "-$signal" "$pid" 2> /dev/null || true
  if wait "$pid" 2> /dev/null; then last_status=0; else last_status=$?; fi
}

# Seconds "$@" takes uninterrupted (its output is discarded).
timed() {
  local start end
  start=$(date +%s.%N)
  "$@" > /dev/null 2>&1
  end=$(date +%s.%N)
  awk -v a="$start" -v b="$end" 'BEGIN { printf "%.3f", b - a }'
}

# A folder's files and their hashes, sorted: two folders with the same listing are the same.
listing() { (cd "$1" && find . -type f ! -name '.sparkvla.lock' -print0 | sort -z | xargs -0 sha256sum); }

# Every episode's result without its timings, sorted, and whether any episode is repeated.
episodes() {
  python3 - "$1" << 'EOF'
import json, sys
# A last line without its newline is an unfinished write, as the readers treat it.
lines = open(sys.argv[1] + "/results.jsonl", "rb").read().split(b"\n")[:-1]
rows = [json.loads(l) for l in lines]
for r in rows:
    r.pop("decision_seconds", None)
keys = [(r["policy"], r["condition"], r["case"], r["rollout"], r["split"]) for r in rows]
assert len(keys) == len(set(keys)), "an episode is recorded twice"
for line in sorted(json.dumps(r, sort_keys=True) for r in rows):
    print(line)
EOF
}

row() { # name trials survived
  local lost=$(($2 - $3))
  lost_total=$((lost_total + lost))
  rows+=("| $1 | $2 | $3 | $lost |")
  echo "faults: $1: $3 of $2 survived" >&2
}

# --- inputs ---------------------------------------------------------------------------------
"$bin" dataset synth --out "$work/data" --episodes 6 --kind mixed --seed 5 > /dev/null
"$bin" labels build --dataset "$work/data" --out "$work/labels" --config configs/labels.toml > /dev/null
train_sets=(--set "data.labels=$work/labels" --set data.validation=
  --set train.pretrain.steps=6 --set train.pretrain.batch=4 --set train.pretrain.warmup=1
  --set train.planner.steps=6 --set train.planner.batch=4 --set train.planner.warmup=1
  --set train.selector.steps=60 --set train.selector.batch=4 --set train.selector.warmup=2
  --set train.checkpoint_every=5 --set train.validate_every=0)
train_fresh() { "$bin" train --config configs/mini.toml "${train_sets[@]}" --set "train.run_dir=$1"; }
# Trains $1 to the end: resumes what a killed run left, or starts again where it left no run.
train_finish() {
  if [[ -f $1/config.toml ]]; then "$bin" train --resume "$1"; else train_fresh "$1"; fi
}
train_command=("$bin" train --config configs/mini.toml "${train_sets[@]}")
# The final weights of every phase, tensor by tensor: each tensor's name, dtype, shape and
# bytes. (Two uninterrupted runs write the same tensors byte for byte, but the order of the
# safetensors header's metadata map, and the optimizer file's record order, vary run to run.)
weights() {
  python3 - "$1" << 'EOF'
import hashlib, json, pathlib, struct, sys
run = pathlib.Path(sys.argv[1])
for phase in ["pretrain", "planner", "selector"]:
    checkpoints = run / phase / "checkpoints"
    if not (checkpoints / "last").is_file():
        print(phase, "no checkpoint")
        continue
    last = checkpoints / (checkpoints / "last").read_text().strip()
    for path in [last / "model.safetensors", last / "policy" / "selector.safetensors"]:
        if not path.is_file():
            continue
        data = path.read_bytes()
        size = struct.unpack("<Q", data[:8])[0]
        header = json.loads(data[8 : 8 + size])
        header.pop("__metadata__", None)
        digest = hashlib.sha256(json.dumps(header, sort_keys=True).encode())
        digest.update(data[8 + size :])
        print(phase, last.name, path.name, digest.hexdigest())
EOF
}

# --- train: SIGKILL, then SIGTERM -----------------------------------------------------------
span=$(timed train_fresh "$work/train-ref")
reference=$(weights "$work/train-ref")
for signal in KILL TERM; do
  survived=0
  for ((i = 0; i < trials; i++)); do
    run="$work/train-$signal-$i"
    kill_at_random "$signal" "$span" "${train_command[@]}" --set "train.run_dir=$run"
    clean=yes
    # A SIGTERM must stop the run cleanly: exit 0 with a checkpoint (or the run finished),
    # unless it came before the process had started at all (nothing printed yet).
    if [[ $signal == TERM && $last_status -ne 0 ]] && [[ $last_status -ne 143 || -s $work/last.log ]]; then
      clean=no
    fi
    if train_finish "$run" > /dev/null 2>&1 && [[ $clean == yes && $(weights "$run") == "$reference" ]]; then
      survived=$((survived + 1))
    fi
    rm -rf "$run"
  done
  row "train (SIG$signal, resume)" "$trials" "$survived"
done
policy="$work/train-ref/selector/checkpoints/$(cat "$work/train-ref/selector/checkpoints/last")/policy"

# --- eval sim: SIGKILL and SIGTERM, rerun ---------------------------------------------------
eval_args=(eval sim --policy "$policy" --conditions all --cases 3 --workers 2)
span=$(timed "$bin" "${eval_args[@]}" --out "$work/eval-ref")
reference=$(episodes "$work/eval-ref")
for signal in KILL TERM; do
  survived=0
  for ((i = 0; i < trials; i++)); do
    out="$work/eval-$signal-$i"
    kill_at_random "$signal" "$span" "$bin" "${eval_args[@]}" --out "$out"
    if "$bin" "${eval_args[@]}" --out "$out" > /dev/null 2>&1 && [[ $(episodes "$out") == "$reference" ]]; then
      survived=$((survived + 1))
    fi
    rm -rf "$out"
  done
  row "eval sim (SIG$signal, rerun)" "$trials" "$survived"
done

# --- collect, labels build, import mcap: SIGKILL; the output is absent or whole --------------
# $1 name, $2 output folder, then the command. After each kill the output must be absent
# (then a rerun makes it) or identical to the uninterrupted run's: never half.
absent_or_whole() {
  local name=$1 out=$2
  shift 2
  span=$(timed "$@")
  local reference
  reference=$(listing "$out")
  local survived=0 i
  for ((i = 0; i < trials; i++)); do
    rm -rf "$out" "$out.partial" "$(dirname "$out")/.$(basename "$out").partial"
    kill_at_random KILL "$span" "$@"
    if [[ ! -e $out ]]; then
      "$@" > /dev/null 2>&1 || continue
    fi
    [[ $(listing "$out") == "$reference" ]] && survived=$((survived + 1))
  done
  row "$name (SIGKILL, rerun)" "$trials" "$survived"
}
absent_or_whole "collect" "$work/demos" "$bin" collect --split train --episodes 8 --workers 2 --out "$work/demos"
absent_or_whole "labels build" "$work/labels-k" \
  "$bin" labels build --dataset "$work/data" --out "$work/labels-k" --config configs/labels.toml
"$bin" dataset synth-mcap --out "$work/recording.mcap" > /dev/null
absent_or_whole "import mcap" "$work/imported" "$bin" import mcap --input "$work/recording.mcap" \
  --map configs/mcap-map.synthetic.toml --out "$work/imported"

# --- a full disk and a read-only output -----------------------------------------------------
small() { # a tmpfs of $2 at $1, or nothing where mounting is not allowed
  mkdir -p "$1"
  mount -t tmpfs -o "size=$2" tmpfs "$1" 2> /dev/null || return 1
  mounts+=("$1")
}
one_line_error() { [[ $1 -ne 0 && $(grep -c . "$work/last.log") -eq 1 ]]; }
if small "$work/full" 60m; then
  # Training onto a disk that fills up: a one-line error, and the checkpoint before it whole
  # (the run, copied to a disk with room, resumes to the uninterrupted weights).
  set +e
  train_fresh "$work/full/run" > "$work/last.log" 2>&1
  status=$?
  set -e
  grep -v "^\s*$" "$work/last.log" | tail -1 > "$work/last.tail"
  survived=0
  if [[ $status -ne 0 ]] && grep -q "No space left" "$work/last.tail"; then
    cp -r "$work/full/run" "$work/full-copy"
    train_finish "$work/full-copy" > /dev/null 2>&1 && [[ $(weights "$work/full-copy") == $(weights "$work/train-ref") ]] \
      && survived=1
  fi
  row "train (disk full)" 1 "$survived"
  # An evaluation onto a full disk: a one-line error, every line before it whole.
  rm -rf "$work/full/run"
  # Room for the settings and a few results, not for all of them.
  room=$(df --output=avail -k "$work/full" | tail -1)
  dd if=/dev/zero of="$work/full/filler" bs=1k count=$((room - 48)) status=none 2> /dev/null || true
  set +e
  "$bin" "${eval_args[@]}" --out "$work/full/eval" > /dev/null 2> "$work/last.log"
  status=$?
  set -e
  survived=0
  if one_line_error "$status" && grep -q "No space left" "$work/last.log"; then
    if [[ ! -e $work/full/eval/results.jsonl ]] || episodes "$work/full/eval" > /dev/null 2>&1; then
      survived=1
    fi
  fi
  row "eval sim (disk full)" 1 "$survived"
else
  rows+=("| train, eval sim (disk full) | skipped: this user may not mount a tmpfs | | |")
fi
if small "$work/ro" 256m; then
  # A finished evaluation and a trained run on a folder remounted read-only: rerunning them
  # is a one-line error and leaves them as they were.
  cp -a "$work/eval-ref" "$work/ro/eval"
  cp -a "$work/train-ref" "$work/ro/run"
  before=$(listing "$work/ro")
  mount -o remount,ro "$work/ro"
  survived=0
  for command in "eval" "train"; do
    set +e
    if [[ $command == eval ]]; then
      "$bin" "${eval_args[@]}" --out "$work/ro/eval" > /dev/null 2> "$work/last.log"
    else
      "$bin" train --resume "$work/ro/run" > /dev/null 2> "$work/last.log"
    fi
    status=$?
    set -e
    one_line_error "$status" && grep -q "Read-only" "$work/last.log" && survived=$((survived + 1))
  done
  [[ $(listing "$work/ro") == "$before" ]] || survived=0
  row "eval sim, train (read-only output)" 2 "$survived"
else
  rows+=("| eval sim, train (read-only output) | skipped: this user may not mount a tmpfs | | |")
fi

echo
echo "| command | trials | survived | lost data |"
echo "|---|---:|---:|---:|"
printf '%s\n' "${rows[@]}"
if [[ $lost_total -ne 0 ]]; then
  echo "faults: $lost_total trials lost data" >&2
  exit 1
fi
