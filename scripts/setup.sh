#!/usr/bin/env bash
# Installs everything the project needs on a fresh Debian machine with Python 3.11:
# Debian packages (EGL for MuJoCo rendering), the venv and the locked pip packages.
set -euo pipefail
cd "$(dirname "$0")/.."

need_apt=()
# prometheus (server + promtool) and chromium back the observability and browser tests; iproute2 (ip, ss) the
# two-host test in network namespaces.
for pkg in libegl1 libegl-mesa0 libgl1-mesa-dri libgles2 libopengl0 libgl1 prometheus chromium iproute2; do
  dpkg -s "$pkg" >/dev/null 2>&1 || need_apt+=("$pkg")
done
if [ ${#need_apt[@]} -gt 0 ]; then
  echo "setup: installing Debian packages: ${need_apt[*]}"
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${need_apt[@]}"
fi

PYTHON=${PYTHON:-python3.11}
if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv with $PYTHON"
  "$PYTHON" -m venv .venv
fi
.venv/bin/pip install -q --upgrade pip wheel setuptools
# torch==2.13.0 resolves to the CPU build on local disk; the lock keeps every other version fixed.
.venv/bin/pip install -q -r requirements.lock
.venv/bin/pip install -q --no-deps -e .
echo "setup: done"
