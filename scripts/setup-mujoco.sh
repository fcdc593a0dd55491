#!/usr/bin/env bash
# Makes MuJoCo 3.17.0 available to the build: takes libmujoco.so from PyPI's mujoco==3.17.0
# wheel (the exact version mujoco-rs 7.0.0+mj-3.17.0 checks at every model load) and links it
# as .mujoco/lib/libmujoco.so, the folder .cargo/config.toml names in MUJOCO_DYNAMIC_LINK_DIR.
# Installs Debian's EGL/Mesa packages for offscreen rendering when they are missing.
# Idempotent: a second run only checks.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
version=3.17.0
lib="$root/.mujoco/lib"
so="$lib/libmujoco.so.$version"

missing=()
for package in libegl1 libegl-mesa0 libgl1-mesa-dri; do
  dpkg-query -W -f='${Status}' "$package" 2>/dev/null | grep -q "install ok installed" || missing+=("$package")
done
if [ ${#missing[@]} -gt 0 ]; then
  echo "installing ${missing[*]} (offscreen rendering through EGL)"
  sudo_cmd=$([ "$(id -u)" -eq 0 ] && echo "" || echo "sudo")
  $sudo_cmd apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo_cmd apt-get install -y -qq "${missing[@]}" >/dev/null
fi

if [ ! -f "$so" ]; then
  wheel_dir=$(mktemp -d)
  trap 'rm -rf "$wheel_dir"' EXIT
  python3 -m pip download --quiet --disable-pip-version-check --no-deps --only-binary :all: \
    "mujoco==$version" -d "$wheel_dir"
  mkdir -p "$lib"
  python3 - "$wheel_dir" "$lib" "$version" <<'PY'
import pathlib, sys, zipfile
wheel_dir, lib, version = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2]), sys.argv[3]
wheel = next(wheel_dir.glob("mujoco-*.whl"))
name = f"mujoco/libmujoco.so.{version}"
with zipfile.ZipFile(wheel) as archive:
    target = lib / f"libmujoco.so.{version}"
    target.write_bytes(archive.read(name))
    target.chmod(0o755)
PY
fi
ln -sfn "libmujoco.so.$version" "$lib/libmujoco.so"
echo "MuJoCo $version ready: $lib/libmujoco.so"
