#!/usr/bin/env bash
# Undo setup_hosts.sh: end every process left in the namespaces dvcA and dvcB (their sshd included),
# delete the namespaces (their veth pairs go with them), the bridge dvcbr0 and STATE_DIR. Safe to run
# when nothing is set up.
#
#   bash tests/netns/teardown_hosts.sh [STATE_DIR]   (default $DVC_NETNS_DIR or /tmp/dvc-netns)
set -uo pipefail
state="${1:-${DVC_NETNS_DIR:-/tmp/dvc-netns}}"
for name in dvcA dvcB; do
    if ip netns list | grep -qw "$name"; then
        pids="$(ip netns pids "$name" 2>/dev/null)"
        [ -n "$pids" ] && kill -TERM $pids 2>/dev/null
        for _ in $(seq 20); do
            [ -z "$(ip netns pids "$name" 2>/dev/null)" ] && break
            sleep 0.1
        done
        pids="$(ip netns pids "$name" 2>/dev/null)"
        [ -n "$pids" ] && kill -KILL $pids 2>/dev/null
        ip netns del "$name"
    fi
    ip link show "$name-h" >/dev/null 2>&1 && ip link del "$name-h"
done
ip link show dvcbr0 >/dev/null 2>&1 && ip link del dvcbr0
case "$state" in
    /tmp/*|/var/tmp/*) rm -rf "$state" ;;
    *) rm -f "$state"/client_key* "$state"/known_hosts "$state"/authorized_keys "$state"/host_key_* \
             "$state"/sshd_* && rmdir "$state" 2>/dev/null ;;
esac
exit 0
