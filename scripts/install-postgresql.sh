#!/usr/bin/env bash
# Installs Debian's PostgreSQL server for the store's tests on the PostgreSQL backend
# (tests/pg_support), when it is missing. The tests start a throwaway cluster of their own on
# a Unix socket; the package's own cluster and service are never used.
set -euo pipefail
source "$(dirname "$0")/apt-install.sh"
if ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1; then
  exit 0
fi
apt_install postgresql "for the PostgreSQL backend's tests"
ls /usr/lib/postgresql/*/bin/initdb >/dev/null
