#!/usr/bin/env bash
# Set up and run the simulated handover demo (no hardware, no flags). Extra arguments go to launch.py.
# It runs on a private loopback-only bus (a network namespace) when this machine can make one, so
# the demo never talks to anything else; otherwise on LCM's default URL (ttl=0: this host only).
set -euo pipefail
cd "$(dirname "$0")/.."
tools/setup.sh
if unshare -n true 2>/dev/null || unshare -r -n true 2>/dev/null; then
  exec tools/netns.sh .venv/bin/python launch.py "$@"
fi
exec .venv/bin/python launch.py "$@"
