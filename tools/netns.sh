#!/usr/bin/env bash
# Run a command in a private network namespace whose only network is loopback with multicast:
# an isolated LCM bus that no other machine can hear. Needs root or unprivileged user namespaces.
#   tools/netns.sh python launch.py
set -euo pipefail
if [ "${GG_IN_NETNS:-}" = 1 ]; then exec "$@"; fi
inner='ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo && GG_IN_NETNS=1 exec "$@"'
if [ "$(id -u)" = 0 ]; then
  exec unshare -n -- bash -c "$inner" bash "$@"
else
  exec unshare -r -n -- bash -c "$inner" bash "$@"
fi
