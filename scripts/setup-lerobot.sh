#!/usr/bin/env bash
# Creates the venv with the `lerobot` package 0.4.4 (it pulls torch with CUDA, 8 GB), the
# writer of the interop fixtures: `.venv-lerobot/bin/python scripts/make_lerobot_fixtures.py
# crates/data/tests/fixtures/lerobot` regenerates them. The tests read the committed
# fixtures and do not need it; scripts/check_lerobot_interop.py (CI, where the venv exists)
# reads datasets sparkvla writes back in LeRobot. The venv lives outside the clone, in the
# cache folder the build uses too (every clone of the machine shares its 8 GB), and
# `.venv-lerobot` links to it; a `.venv-lerobot` folder made by hand is used as it is.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
link="$root/.venv-lerobot"
if [ -d "$link" ] && [ ! -L "$link" ]; then
  venv="$link"
else
  venv="${XDG_CACHE_HOME:-$HOME/.cache}/sparkvla/venv-lerobot"
  mkdir -p "$(dirname "$venv")"
  ln -sfn "$venv" "$link"
fi
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
fi
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check "lerobot==0.4.4"
"$venv/bin/python" -c "import lerobot, av; print('lerobot', lerobot.__version__, 'with PyAV', av.__version__, 'ready in $venv')"
