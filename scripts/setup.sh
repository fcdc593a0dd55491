#!/usr/bin/env bash
# Everything the build and the tests need on a fresh Debian or Ubuntu machine:
# - FFmpeg's libraries with their headers (cameras stored as AV1 / H.264 / HEVC video are
#   decoded by libavcodec; the bindings to it are generated at build time with libclang);
# - zstd's library, which the parquet and MCAP readers link instead of compiling zstd's C
#   sources (a minute of a cold build on 2 cores);
# - MuJoCo 3.17.0 and the EGL packages of its offscreen renderer (scripts/setup-mujoco.sh).
# Idempotent: a second run only checks.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)

missing=()
for package in libavcodec-dev libavformat-dev libavutil-dev libswscale-dev libclang-dev libzstd-dev pkg-config; do
  dpkg-query -W -f='${Status}' "$package" 2>/dev/null | grep -q "install ok installed" || missing+=("$package")
done
if [ ${#missing[@]} -gt 0 ]; then
  echo "installing ${missing[*]} (video decoding through FFmpeg, zstd)"
  sudo_cmd=$([ "$(id -u)" -eq 0 ] && echo "" || echo "sudo")
  $sudo_cmd apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo_cmd apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi
echo "FFmpeg ready: libavcodec $(pkg-config --modversion libavcodec)"

bash "$root/scripts/setup-mujoco.sh"
