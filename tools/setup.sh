#!/usr/bin/env bash
# One-command, idempotent setup: Debian packages (as root), .venv with pinned packages, the wheel
# CMake path fix, and the colcon build. Each step is skipped when its inputs did not change.
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
cd "$ROOT"
PY="${PYTHON:-python3.11}"
command -v "$PY" >/dev/null 2>&1 || PY=python3
log() { echo "[setup] $*"; }

# 1. Debian packages for headless MuJoCo rendering (EGL through Mesa); with DLGPD_TEST_PKGS=1
# (make test) also Chromium and its WebDriver, which the report's browser test opens pages in.
DEB_PKGS=(libegl1 libegl-mesa0 libgl1-mesa-dri libgles2)
[ "${DLGPD_TEST_PKGS:-0}" = 1 ] && DEB_PKGS+=(chromium chromium-driver)
missing=()
for p in "${DEB_PKGS[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ]; then
    log "installing Debian packages: ${missing[*]}"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}"
  else
    log "WARNING: missing Debian packages ${missing[*]} (run as root or: sudo apt-get install ${missing[*]})"
  fi
fi

# 2. Virtual environment with pinned requirements.
if [ ! -x .venv/bin/python ]; then
  log "creating .venv with $PY"
  "$PY" -m venv .venv
fi
req_hash="$(sha256sum requirements.txt tools/fix_wheel_cmake_paths.py | sha256sum | cut -c1-16)"
if [ "$(cat .venv/.req-stamp 2>/dev/null)" != "$req_hash" ]; then
  log "installing pinned requirements"
  .venv/bin/python -m pip install -q --disable-pip-version-check -r requirements.txt
  .venv/bin/python tools/fix_wheel_cmake_paths.py
  echo "$req_hash" > .venv/.req-stamp
fi

# 3. colcon build of ros_ws/src and packages/ (skipped when no source file changed).
# shellcheck disable=SC1091
. tools/env.sh
src_hash="$(find ros_ws/src packages -type f \( -name '*.py' -o -name '*.msg' -o -name '*.srv' \
  -o -name '*.xml' -o -name '*.txt' -o -name '*.cfg' -o -name '*.yaml' -o -name '*.xml' \
  -o -path '*/resource/*' \) -not -path '*/__pycache__/*' -not -name '*.egg-info' \
  -print0 | sort -z | xargs -0 sha256sum | sha256sum | cut -c1-16)"
if [ "$(cat ros_ws/.build-stamp 2>/dev/null)" != "$src_hash" ] || [ ! -f ros_ws/install/local_setup.bash ]; then
  log "colcon build"
  (cd ros_ws && colcon --log-base log build --base-paths src ../packages \
      --build-base build --install-base install --symlink-install \
      --event-handlers console_cohesion- summary+ \
      --cmake-args -DPython3_EXECUTABLE="$VIRTUAL_ENV/bin/python" -DBUILD_TESTING=OFF \
      >/tmp/dlgpd-colcon-$$.log 2>&1) || { cat /tmp/dlgpd-colcon-$$.log; exit 1; }
  tail -3 /tmp/dlgpd-colcon-$$.log; rm -f /tmp/dlgpd-colcon-$$.log
  echo "$src_hash" > ros_ws/.build-stamp
fi
log "ready"
