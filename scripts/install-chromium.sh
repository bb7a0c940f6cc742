#!/usr/bin/env bash
# Installs Debian's chromium for the dashboard's browser test (tests/dashboard_browser.rs),
# when it is missing. The test drives this system browser through Playwright and never
# downloads one (`playwright install` is never run).
set -euo pipefail
source "$(dirname "$0")/apt-install.sh"
if command -v chromium >/dev/null 2>&1; then
  exit 0
fi
apt_install chromium "for the browser test"
command -v chromium >/dev/null
