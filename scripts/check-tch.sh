#!/usr/bin/env bash
# Builds sparkvla with the libtorch backend (feature `tch`) against PyPI's torch==2.9.0 and
# runs the scorer benchmark on `--device libtorch`, next to the PyTorch eager reference.
#
#   bash scripts/check-tch.sh [extra `bench scorer` arguments, e.g. --preset mini]
#
# torch comes from the venv of scripts/setup-torch.sh (installed when missing).
# LIBTORCH_USE_PYTORCH=1 makes torch-sys build against that torch instead of downloading
# libtorch; the binary then needs torch's lib folder on LD_LIBRARY_PATH at run time.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
venv="$root/.venv-torch"
if ! "$venv/bin/python" -c "import torch" 2>/dev/null; then
  bash scripts/setup-torch.sh
fi
torch_lib=$("$venv/bin/python" -c "import os, torch; print(os.path.join(os.path.dirname(torch.__file__), 'lib'))")
export PATH="$venv/bin:$PATH" LIBTORCH_USE_PYTORCH=1
export LD_LIBRARY_PATH="$torch_lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
cargo build --release --features tch --quiet
bin=${CARGO_TARGET_DIR:-target}/release/sparkvla
"$bin" bench scorer --device libtorch --python "$venv/bin/python" "$@"
