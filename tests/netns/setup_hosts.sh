#!/usr/bin/env bash
# Two test "hosts" for the multi-host cluster test: Linux network namespaces dvcA (10.77.0.1) and
# dvcB (10.77.0.2), joined by the bridge dvcbr0 in the root namespace (10.77.0.254), each running
# its own sshd that accepts one generated client key. Idempotent: an earlier set-up is torn down
# first. Needs root and `ip netns`; installs Debian's openssh-server with apt-get when sshd is missing.
#
#   bash tests/netns/setup_hosts.sh [STATE_DIR]     (default $DVC_NETNS_DIR or /tmp/dvc-netns)
#
# STATE_DIR then holds client_key (ssh -i), known_hosts (UserKnownHostsFile) and the sshd files.
# Traffic stays inside 10.77.0.0/24 on these namespaces; nothing is routed anywhere else.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
state="${1:-${DVC_NETNS_DIR:-/tmp/dvc-netns}}"
hosts=("dvcA 10.77.0.1" "dvcB 10.77.0.2")
bridge=dvcbr0
bridge_address=10.77.0.254/24

if [ "$(id -u)" != 0 ]; then
    echo "setup_hosts.sh: needs root (network namespaces, sshd)" >&2
    exit 2
fi
command -v ip >/dev/null || { echo "setup_hosts.sh: needs iproute2 (ip)" >&2; exit 2; }
if [ ! -x /usr/sbin/sshd ] || ! command -v ssh >/dev/null || ! command -v ssh-keygen >/dev/null; then
    echo "setup_hosts.sh: installing openssh-server and openssh-client" >&2
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq
    apt-get install -y -qq --no-install-recommends openssh-server openssh-client >/dev/null
fi

bash "$here/teardown_hosts.sh" "$state"
mkdir -p "$state" /run/sshd
chmod 700 "$state"
ssh-keygen -q -t ed25519 -N "" -C dvc-test-client -f "$state/client_key"
cp "$state/client_key.pub" "$state/authorized_keys"
: > "$state/known_hosts"

ip link add "$bridge" type bridge
ip addr add "$bridge_address" dev "$bridge"
ip link set "$bridge" up
for entry in "${hosts[@]}"; do
    read -r name address <<<"$entry"
    ip netns add "$name"
    ip link add "$name-h" type veth peer name eth0 netns "$name"
    ip link set "$name-h" master "$bridge" up
    ip -n "$name" addr add "$address/24" dev eth0
    ip -n "$name" link set lo up
    ip -n "$name" link set eth0 up
    ssh-keygen -q -t ed25519 -N "" -C "$name" -f "$state/host_key_$name"
    echo "$address $(cut -d' ' -f1,2 "$state/host_key_$name.pub")" >> "$state/known_hosts"
    cat > "$state/sshd_config_$name" <<CONFIG
Port 22
HostKey $state/host_key_$name
PidFile $state/sshd_$name.pid
AuthorizedKeysFile $state/authorized_keys
PermitRootLogin prohibit-password
PubkeyAuthentication yes
PasswordAuthentication no
KbdInteractiveAuthentication no
UsePAM no
StrictModes no
PrintMotd no
ClientAliveInterval 5
ClientAliveCountMax 3
MaxStartups 64
MaxSessions 64
LogLevel ERROR
CONFIG
    ip netns exec "$name" /usr/sbin/sshd -f "$state/sshd_config_$name" -o "ListenAddress=$address" \
        -E "$state/sshd_$name.log"
done

# ready once every sshd accepts our key
for entry in "${hosts[@]}"; do
    read -r name address <<<"$entry"
    for _ in $(seq 50); do
        if ssh -F none -i "$state/client_key" -o BatchMode=yes -o UserKnownHostsFile="$state/known_hosts" \
               -o StrictHostKeyChecking=yes -o ConnectTimeout=2 "root@$address" true 2>/dev/null; then
            continue 2
        fi
        sleep 0.2
    done
    echo "setup_hosts.sh: sshd in $name ($address) does not accept the test key; see $state/sshd_$name.log" >&2
    exit 1
done
echo "test hosts ready: dvcA 10.77.0.1, dvcB 10.77.0.2 (ssh -i $state/client_key, known_hosts $state/known_hosts)"
