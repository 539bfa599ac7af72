#!/usr/bin/env bash
# Start a Flower SuperNode in the foreground (exec).
#
# Usage: deploy/supernode.sh --home DIR --superlink HOST:PORT (--ca FILE [--key FILE] | --insecure)
#                            [--port 9400] [--cold] --node-config 'partition-id=0 num-partitions=2'
#   --home DIR       this SuperNode's Flower home (FLWR_HOME; the installed app lands in DIR/apps)
#   --superlink      the SuperLink's address; HOST must be a SAN of its certificate
#   --ca FILE        the CA certificate (ca.crt from deploy/gen-certs.sh) that signed the SuperLink's
#   --key FILE       this node's private key (deploy/gen-keys.sh) when the SuperLink requires authentication
#   --port           this node's local ClientApp API port (one per SuperNode on a host; 127.0.0.1 only)
#   --node-config    which data this node owns, e.g. 'partition-id=3 num-partitions=10' (manifest partition),
#                    or 'data-dir="/data/argoverse" client-id=7' (its own Argoverse-format scenes)
#   --cold           Flower's default isolation: a fresh flwr-clientapp process per message (imports torch and
#                    loads the data again each time). Default: warm, i.e. `--isolation process` with
#                    deploy/warm_clientapp.py running every ClientApp task of a run in one process (restarted if
#                    it ends while the SuperNode runs; it exits with the SuperNode)
#   --insecure       plain HTTP: LOCAL TESTING ONLY
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/common.sh"
home=""; link=""; ca=""; key=""; port="9400"; node_config=""; insecure=0; warm=1
while [ $# -gt 0 ]; do
  case "$1" in
    --home) home="$2"; shift 2 ;;
    --superlink) link="$2"; shift 2 ;;
    --ca) ca="$2"; shift 2 ;;
    --key) key="$2"; shift 2 ;;
    --port) port="$2"; shift 2 ;;
    --node-config) node_config="$2"; shift 2 ;;
    --insecure) insecure=1; shift ;;
    --cold) warm=0; shift ;;
    *) die "unknown argument '$1' (see the header of $0)" ;;
  esac
done
[ -n "$home" ] && [ -n "$link" ] && [ -n "$node_config" ] || die "--home, --superlink and --node-config are required"
need_bin flower-supernode
mkdir -p "$home"; home="$(cd "$home" && pwd)"
args=(--superlink "$link" --port "$port" --node-config "$node_config")
if [ "$insecure" = 1 ]; then
  echo "WARNING: insecure SuperNode (no TLS) -- local testing only" >&2
  args+=(--insecure)
else
  [ -r "$ca" ] || die "--ca FILE (the CA certificate) is required for TLS (or --insecure for a local test)"
  args+=(--root-certificates "$(cd "$(dirname "$ca")" && pwd)/$(basename "$ca")")
  if [ -n "$key" ]; then
    [ -r "$key" ] || die "private key $key not readable"
    args+=(--auth-supernode-private-key "$(cd "$(dirname "$key")" && pwd)/$(basename "$key")")
  fi
fi
export FLWR_HOME="$home"
cd "$home"
if [ "$warm" = 1 ]; then
  args+=(--isolation process)
  py="$FLWR_BIN_DIR/python"; [ -x "$py" ] || py="$(command -v python3)"
  sn_pid=$$  # this shell's PID is the SuperNode's after the exec below
  ( while kill -0 "$sn_pid" 2>/dev/null; do
      "$py" "$DEPLOY_DIR/warm_clientapp.py" --runtime-api-address "127.0.0.1:$port" --parent-pid "$sn_pid" || true
      sleep 1
    done ) &
fi
exec "$FLWR_BIN_DIR/flower-supernode" "${args[@]}"
