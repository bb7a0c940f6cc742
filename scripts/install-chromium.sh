#!/usr/bin/env bash
# Installs Debian's chromium for the dashboard's browser test (tests/dashboard_browser.rs),
# when it is missing. The test drives this system browser through Playwright and never
# downloads one (`playwright install` is never run).
set -euo pipefail
if command -v chromium >/dev/null 2>&1; then
  exit 0
fi
echo "setup: installing Debian's chromium for the browser test" >&2
if [ "$(id -u)" = 0 ]; then
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null
elif command -v sudo >/dev/null 2>&1; then
  sudo apt-get update -qq
  sudo DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null
else
  echo "setup: chromium is missing and this user cannot install it; run: apt-get install chromium" >&2
  exit 1
fi
command -v chromium >/dev/null
