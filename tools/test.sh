#!/usr/bin/env bash
# Set up and run the test suite. Tests run inside a private network namespace with loopback
# multicast when one can be made (no test can reach another machine), plainly otherwise.
# Extra arguments go to pytest, e.g. tools/test.sh -k tactile
set -euo pipefail
cd "$(dirname "$0")/.."
tools/setup.sh test
run=(.venv/bin/python -m pytest -q "$@")
if unshare -n true 2>/dev/null || unshare -r -n true 2>/dev/null; then
  exec tools/netns.sh "${run[@]}"
fi
echo "test.sh: no private network namespace here; running on the host's loopback (ttl=0)" >&2
exec "${run[@]}"
