#!/usr/bin/env bash
# Creates .venv-lerobot with the `lerobot` package 0.4.4 (it pulls torch with CUDA, 8 GB), the
# writer of the interop fixtures: `.venv-lerobot/bin/python scripts/make_lerobot_fixtures.py
# crates/data/tests/fixtures/lerobot` regenerates them. The tests read the committed
# fixtures and do not need it; scripts/check_lerobot_interop.py (CI, where the venv exists)
# reads datasets sparkvla writes back in LeRobot.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
venv="$root/.venv-lerobot"
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
fi
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check "lerobot==0.4.4"
"$venv/bin/python" -c "import lerobot, av; print('lerobot', lerobot.__version__, 'with PyAV', av.__version__, 'ready in $venv')"
