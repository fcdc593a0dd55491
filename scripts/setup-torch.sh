#!/usr/bin/env bash
# Creates .venv-torch at the repository root with the exact packages of
# scripts/requirements-torch.txt (torch 2.9.0, transformers 4.57.1, ...), used by
# scripts/make_goldens.py to regenerate crates/model/tests/goldens/:
#
#   bash scripts/setup-torch.sh && .venv-torch/bin/python scripts/make_goldens.py
#
# and by `sparkvla bench scorer` and `bench selector` for their PyTorch references
# (scripts/bench_reference.py, scripts/bench_selector_reference.py).
#
# Everything comes from PyPI. The list is fully pinned and installed with --no-deps, so torch's
# metadata does not pull the ~3 GB of CUDA wheels it asks for: only the CUDA libraries torch needs
# to import at all are listed (about 2.5 GB of downloads; see the header of the requirements file).
# (`pip check` therefore reports nvidia-cuda-nvrtc-cu12, nvidia-cusolver-cu12, nvidia-nvtx-cu12 and
# triton as missing: they are left out on purpose.) No GPU is used. Measured here: about 1 min 45 s
# on a fresh venv (5.8 GB on disk), about 5 s when already set up (a second run only checks).
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
venv="$root/.venv-torch"
reqs="$root/scripts/requirements-torch.txt"

if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
fi
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check \
  --no-deps --only-binary=:all: -r "$reqs"
"$venv/bin/python" - <<'EOF'
import numpy, safetensors, torch, transformers
assert torch.__version__.split("+")[0] == "2.9.0", torch.__version__
assert transformers.__version__ == "4.57.1", transformers.__version__
x = torch.randn(4, 4)
assert torch.allclose(x @ torch.eye(4), x)
print(
    "torch env ready: torch", torch.__version__, "transformers", transformers.__version__,
    "safetensors", safetensors.__version__, "numpy", numpy.__version__,
    "(CUDA available:", str(torch.cuda.is_available()) + ")",
)
EOF
