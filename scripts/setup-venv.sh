#!/usr/bin/env bash
# Creates (once per machine) the Python environment that provides libtorch for `tch`
# and the ImageNet weights, then links it into the checkout as .venv.
#
# The venv lives outside the clone, keyed by a hash of the pinned requirements, so a
# fresh clone on a machine that already has it reuses it (CI clones afresh every run).
set -euo pipefail
here="$(cd "$(dirname "$0")/.." && pwd)"
req="$here/scripts/requirements.txt"
hash="$(cat "$req" "$here/scripts/convert_weights.py" | sha256sum | cut -c1-16)"
cache="${TERRASENSE_CACHE:-$HOME/.cache/terrasense}"
venv="${TERRASENSE_VENV:-$cache/venv-$hash}"
stamp="$venv/.terrasense-ready"

if [ ! -f "$stamp" ]; then
  echo "setup: creating Python venv with torch==2.13.0 in $venv (first run only, ~1-2 min)" >&2
  mkdir -p "$cache"
  rm -rf "$venv"   # a half-made venv from an interrupted run has no stamp
  python3 -m venv "$venv"
  "$venv/bin/pip" install --quiet --disable-pip-version-check -r "$req"
  mkdir -p "$venv/share/terrasense"
  "$venv/bin/python" "$here/scripts/convert_weights.py" \
    "$venv/share/terrasense/efficientnet-lite0.safetensors"
  touch "$stamp"
fi
# Test tools on top, under their own stamp, so that adding one does not rebuild torch's venv.
test_req="$here/scripts/requirements-test.txt"
test_stamp="$venv/.terrasense-test-$(sha256sum "$test_req" | cut -c1-16)"
if [ ! -f "$test_stamp" ]; then
  echo "setup: installing the test tools of $test_req" >&2
  "$venv/bin/pip" install --quiet --disable-pip-version-check -r "$test_req"
  touch "$test_stamp"
fi
ln -sfn "$venv" "$here/.venv"
