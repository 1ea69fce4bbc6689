#!/usr/bin/env bash
# Make the swarm's per-drone state keys (swarm.state_keys_dir): one random 32-byte key per drone.
#
#   make-drone-keys.sh DIR ID [ID ...]     DIR/drone-ID.key for each id (64 hex digits, mode 0600)
#
# Every drone needs the whole directory (it signs with its own key and verifies its neighbours'
# with theirs), as do swarmctl and a ground station that watch states. Copy DIR to each drone,
# e.g. /etc/swarm-agent/state-keys/ (owner: the agent's user, dir 0700, files 0600), and set
# `swarm.state_keys_dir: /etc/swarm-agent/state-keys` (docs/swarm_bus.md, "Authenticated states").
# An existing key is never replaced: remove it first to rotate it (then every drone needs the new one).
set -euo pipefail
umask 077

usage() { sed -n '2,10p' "$0" >&2; exit 2; }
[ $# -ge 2 ] || usage
dir=$1; shift
mkdir -p "$dir"
chmod 700 "$dir"
for id in "$@"; do
    [[ $id =~ ^[0-9]+$ ]] && [ "$id" -ge 1 ] && [ "$id" -le 255 ] || { echo "make-drone-keys: bad drone id '$id' (1..255)" >&2; exit 2; }
    key="$dir/drone-$id.key"
    if [ -e "$key" ]; then
        echo "make-drone-keys: $key exists; kept (remove it to make a new one)" >&2
        continue
    fi
    od -An -N32 -tx1 /dev/urandom | tr -d ' \n' > "$key.tmp"
    echo >> "$key.tmp"
    chmod 600 "$key.tmp"
    mv "$key.tmp" "$key"
    echo "$key"
done
