#!/usr/bin/env bash
# Set up and run the test suite. Tests run inside a private network namespace with loopback
# multicast when one can be made (no test can reach another machine), plainly otherwise.
#
# Two passes: the unit and process tests (must pass), then the whole-system tests (marked
# `system`: they start the full simulated system on this machine's cores, so their timing depends
# on the machine's load; a failed one is re-run once, and the re-run is reported).
# Extra arguments go to pytest in both passes, e.g. tools/test.sh -k tactile
set -euo pipefail
cd "$(dirname "$0")/.."
tools/setup.sh test
wrap=()
if unshare -n true 2>/dev/null || unshare -r -n true 2>/dev/null; then
  wrap=(tools/netns.sh)
else
  echo "test.sh: no private network namespace here; running on the host's loopback (ttl=0)" >&2
fi
py=.venv/bin/python
"${wrap[@]}" $py -m pytest -q -m "not system" -p no:cacheprovider "$@"
set +e
"${wrap[@]}" $py -m pytest -q -m system "$@"
rc=$?
set -e
if [ "$rc" = 1 ]; then
  echo "test.sh: re-running the failed whole-system tests once" >&2
  "${wrap[@]}" $py -m pytest -q -m system --lf "$@"
elif [ "$rc" != 0 ] && [ "$rc" != 5 ]; then
  exit "$rc"
fi
