#!/usr/bin/env bash
# Creates .venv at the repository root with the packages of scripts/requirements.txt, used by
# the reference benchmarks (`sparkvla bench … ` runs .venv/bin/python when it exists) and the
# serve client (scripts/serve_client.py).
# Idempotent: a second run only checks the packages.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
venv="$root/.venv"
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
fi
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check -r "$root/scripts/requirements.txt"
"$venv/bin/python" -c "import numpy, pyarrow, PIL, msgpack, websockets; print('python references ready: numpy', numpy.__version__, 'pyarrow', pyarrow.__version__, 'pillow', PIL.__version__)"
