#!/usr/bin/env bash
# Independent peers for the tests, each in its own virtual environment (their dependencies clash with
# ours or with each other): MAVSDK-Python 4.x (bundles its own C++ MAVLink library) and pyparrot
# (an ARSDK3 client for the Bebop). Redone only when missing.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
make_peer() {  # name, packages...
  local dir=".peers/$1"; shift
  [ -f "$dir/.installed" ] && return 0
  rm -rf "$dir"
  "$PYTHON" -m venv "$dir"
  "$dir/bin/python" -m pip install -q --upgrade pip
  "$dir/bin/python" -m pip install -q "$@"
  touch "$dir/.installed"
}
make_peer mavsdk "mavsdk>=4,<5"
make_peer pyparrot pyparrot zeroconf untangle
