#!/usr/bin/env bash
# Start one node of a Ray cluster for Flower's simulation engine, in the foreground (exec `ray start --block`,
# so this PID is the node: stop it with SIGTERM to that PID). Never use `ray stop`: it ends every Ray process on
# the machine, other simulations included.
#
# Usage: deploy/ray_node.sh --head [--port 6379] [--num-cpus N] [--node-ip IP] [--temp-dir DIR]
#        deploy/ray_node.sh --address HEAD_IP:PORT [--num-cpus N] [--node-ip IP] [--temp-dir DIR]
#   --head        the head node (GCS) listening on --port
#   --address     join the cluster whose head is HEAD_IP:PORT
#   --num-cpus    CPUs this node offers (default: all); a ClientApp actor takes client-resources-num-cpus
#   --node-ip     this machine's address as the others reach it (default 127.0.0.1: one machine)
#   --temp-dir    Ray's session folder (default /tmp/ray). A folder of its own keeps this cluster out of
#                 `ray.init()` calls of other simulations on the machine (they look in /tmp/ray)
# Then, on the machine that runs `flwr run` (its SuperLink must be started with RAY_ADDRESS in its environment:
# stop an earlier local SuperLink first, e.g. `make stop`):
#   RAY_ADDRESS=HEAD_IP:PORT flwr run . --stream --federation-config 'num-supernodes=1000 client-resources-num-cpus=1'
# Every node needs the same Python, flwr, torch and this package (the ClientApps run in the workers' Python).
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/common.sh"
role=""; port="6379"; address=""; cpus=""; node_ip="127.0.0.1"; temp_dir=""
while [ $# -gt 0 ]; do
  case "$1" in
    --head) role="head"; shift ;;
    --address) role="worker"; address="$2"; shift 2 ;;
    --port) port="$2"; shift 2 ;;
    --num-cpus) cpus="$2"; shift 2 ;;
    --node-ip) node_ip="$2"; shift 2 ;;
    --temp-dir) temp_dir="$2"; shift 2 ;;
    *) die "unknown argument '$1' (see the header of $0)" ;;
  esac
done
[ -n "$role" ] || die "--head or --address HEAD_IP:PORT is required"
need_bin ray
args=(start --block --disable-usage-stats --node-ip-address "$node_ip")
if [ "$role" = head ]; then args+=(--head --port "$port" --include-dashboard=false); else args+=(--address "$address"); fi
[ -n "$cpus" ] && args+=(--num-cpus "$cpus")
[ -n "$temp_dir" ] && args+=(--temp-dir "$temp_dir")
export RAY_USAGE_STATS_ENABLED=0
exec "$FLWR_BIN_DIR/ray" "${args[@]}"
