#!/usr/bin/env bash
# One-time set-up of a fresh machine: the system libraries headless Blender
# needs (when missing) and the .venv with the pinned Python packages.
set -euo pipefail
cd "$(dirname "$0")/.."

APT_PACKAGES="libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1 libx11-6 libxrender1 libxfixes3 libxi6 \
libxkbcommon0 libsm6 libice6 libxext6 libxcb1 libgl1"
missing=""
for pkg in $APT_PACKAGES; do
  dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || missing="$missing $pkg"
done
if [ -n "$missing" ]; then
  echo "Installing system libraries for headless Blender:$missing"
  SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq $missing
fi

PYTHON="${PYTHON:-python3.11}"
if ! command -v "$PYTHON" >/dev/null; then
  echo "error: $PYTHON not found; Blender 4.2-5.0 (bpy 4.5) needs Python 3.11" >&2
  exit 1
fi
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -r requirements.txt
touch .venv/.ready
echo "Set-up done: .venv ($(.venv/bin/python --version))"
