#!/usr/bin/env bash
# Set up and run the test suite. Tests run inside a private network namespace with loopback
# multicast when one can be made (no test can reach another machine), plainly otherwise.
#
# Two passes: the unit and process tests, then the whole-system tests (marked `system`: they start
# the full simulated system on this machine's cores). Several tests start real processes and check
# rates and deadlines, which a heavily loaded 2-core machine can miss: a failed test is re-run once,
# on its own, and the re-run is reported. A test that fails twice fails the run.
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

pass() {  # pass NAME MARKER-EXPRESSION [pytest args]
  local name=$1 expr=$2; shift 2
  set +e
  "${wrap[@]}" $py -m pytest -q -m "$expr" "$@"
  local rc=$?
  set -e
  if [ "$rc" = 1 ]; then
    echo "test.sh: re-running the failed $name tests once" >&2
    "${wrap[@]}" $py -m pytest -q -m "$expr" --lf "$@"
  elif [ "$rc" != 0 ] && [ "$rc" != 5 ]; then
    exit "$rc"
  fi
}

pass "unit and process" "not system" "$@"
pass "whole-system" "system" "$@"
