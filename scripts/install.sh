#!/usr/bin/env bash
# Installs everything the workbench needs on Debian (bookworm, Python 3.11): the Mesa EGL
# libraries for headless rendering, libusb (open3d-cpu 0.20 links it), chromium and Mesa's Vulkan driver (the
# tests open recordings in Rerun's web and native viewers), a virtual environment in .venv, the package and its pinned
# dependencies. Safe to run again.
set -euo pipefail
cd "$(dirname "$0")/.."
SUDO=""
[ "$(id -u)" = 0 ] || SUDO=sudo
need=()
for p in libegl1 libegl-mesa0 libgl1-mesa-dri libusb-1.0-0 python3-venv; do
  dpkg -s "$p" >/dev/null 2>&1 || need+=("$p")
done
if [ ${#need[@]} -gt 0 ]; then
  echo "installing system packages: ${need[*]}"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need[@]}" >/dev/null
fi
# The browser test's chromium and the Vulkan software driver a headless Rerun viewer renders with
# (python -m workbench.failures --open, its test, the README's screenshots): wanted, not required
# (without them those tests skip and say why).
want=()
for p in chromium mesa-vulkan-drivers libvulkan1; do
  dpkg -s "$p" >/dev/null 2>&1 || want+=("$p")
done
if [ ${#want[@]} -gt 0 ]; then
  echo "installing ${want[*]} (for the viewer tests of recordings)"
  { $SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${want[@]}" >/dev/null; } \
    || echo "warning: ${want[*]} could not be installed; tests/test_browser.py and tests/test_failures.py will skip their viewer checks"
fi
PY=${PYTHON:-python3}
"$PY" -c 'import sys; assert sys.version_info >= (3, 11), "Python >= 3.11 is needed, found " + sys.version.split()[0]'
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e ".[notebooks,test,docs]"
echo "installed: $(.venv/bin/python -c 'import workbench, torch, gtsam, rerun; print("torch", torch.__version__, "| gtsam", gtsam.__version__ if hasattr(gtsam, "__version__") else "4.3.0", "| rerun-sdk", rerun.__version__)')"
