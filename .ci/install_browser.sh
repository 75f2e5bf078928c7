#!/usr/bin/env bash
# Install what the dashboard's browser tests need, idempotently: Debian's chromium (never
# `playwright install`: no browser download from the network) and the playwright Python package
# (it is in the [test] extra; installed here too in case the venv was built without it).
#   VENV=.venv-ci bash .ci/install_browser.sh
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
if [ ! -x /usr/bin/chromium ]; then
  SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  $SUDO apt-get update -q
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -q chromium
fi
if [ -x "$VENV/bin/python" ] && ! "$VENV/bin/python" -c "import playwright" 2>/dev/null; then
  "$VENV/bin/python" -m pip install -q "playwright>=1.40"
fi
/usr/bin/chromium --version
