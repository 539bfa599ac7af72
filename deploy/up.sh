#!/usr/bin/env bash
# Bring up a SuperLink and N SuperNodes on this machine over loopback (127.0.0.1 only), each with its own
# Flower home, TLS + SuperNode authentication by default. Tear down with deploy/down.sh -w WORKDIR.
#
# Usage: deploy/up.sh [-w WORKDIR] [-n N | --nodes FILE] [--port P] [--connection NAME] [--wait SECONDS]
#                     [--no-auth] [--insecure] [--cold]
#   -w WORKDIR    everything goes here (default /tmp/fltp-loopback-$USER): certs/, keys/, home-link/,
#                 home-sn<i>/, home-cli/config.toml, logs/, pids/<name>.pid, launch/<name>.sh, superlink.addr
#   -n N          N SuperNodes with node config 'partition-id=<i> num-partitions=<N>' (default 2)
#   --nodes FILE  one SuperNode per non-empty, non-# line: its node config, e.g.
#                   partition-id=0 num-partitions=3
#                   data-dir="/data/vehicle7" client-id=7
#   --port P      SuperLink port (default: a free one); SuperNode ports are picked free
#   --connection  name of the CLI connection written to WORKDIR/home-cli/config.toml (default fltp-loopback)
#   --wait S      wait up to S seconds until every SuperNode is online (default 120; 0 = do not wait)
#   --no-auth     TLS without SuperNode authentication
#   --insecure    no TLS, no authentication: LOCAL TESTING ONLY
#   --cold        SuperNodes in Flower's default isolation (a fresh ClientApp process per message) instead of
#                 the warm ClientApp process (deploy/warm_clientapp.py; see deploy/supernode.sh)
# Run the app against it:  FLWR_HOME=WORKDIR/home-cli flwr run . fltp-loopback --stream
# Restart one SuperNode:   setsid WORKDIR/launch/sn<i>.sh >> WORKDIR/logs/sn<i>.log 2>&1 &
# The environment (FLTP_DATA_HOME, FLTP_RUNS_HOME, ...) is inherited by every process and saved in launch/.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/common.sh"
work="/tmp/fltp-loopback-${USER:-$(id -un)}"; n=2; nodes_file=""; port=""; conn="fltp-loopback"; wait_s=120
mode="auth"; cold=()
while [ $# -gt 0 ]; do
  case "$1" in
    -w) work="$2"; shift 2 ;;
    -n) n="$2"; shift 2 ;;
    --nodes) nodes_file="$2"; shift 2 ;;
    --port) port="$2"; shift 2 ;;
    --connection) conn="$2"; shift 2 ;;
    --wait) wait_s="$2"; shift 2 ;;
    --no-auth) mode="tls"; shift ;;
    --insecure) mode="insecure"; shift ;;
    --cold) cold=(--cold); shift ;;
    *) die "unknown argument '$1' (see the header of $0)" ;;
  esac
done
need_bin flower-superlink; need_bin flower-supernode; need_bin flwr
py="$FLWR_BIN_DIR/python"; [ -x "$py" ] || py="$(command -v python3)"
mkdir -p "$work"/{logs,pids,launch,home-cli}; work="$(cd "$work" && pwd)"
for f in "$work"/pids/*.pid; do
  [ -e "$f" ] && kill -0 "$(cat "$f")" 2>/dev/null && die "$f: process $(cat "$f") is running; run deploy/down.sh -w $work first"
done
rm -f "$work"/pids/*.pid

configs=()
if [ -n "$nodes_file" ]; then
  while IFS= read -r line || [ -n "$line" ]; do
    line="${line%%#*}"; line="$(echo "$line" | sed 's/^[[:space:]]*//;s/[[:space:]]*$//')"
    [ -n "$line" ] && configs+=("$line")
  done < "$nodes_file"
else
  for ((i = 0; i < n; i++)); do configs+=("partition-id=$i num-partitions=$n"); done
fi
[ "${#configs[@]}" -ge 1 ] || die "no SuperNodes to start"
free_port() { "$py" -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }
port="${port:-$(free_port)}"
addr="127.0.0.1:$port"

# TLS material and keys (kept across runs of up.sh in the same WORKDIR)
link_args=(--home "$work/home-link" --host 127.0.0.1 --port "$port")
node_tls=()
if [ "$mode" = insecure ]; then
  link_args+=(--insecure); node_tls=(--insecure)
else
  [ -e "$work/certs/ca.crt" ] || "$DEPLOY_DIR/gen-certs.sh" "$work/certs" >/dev/null
  link_args+=(--certs "$work/certs"); node_tls=(--ca "$work/certs/ca.crt")
  [ "$mode" = tls ] && link_args+=(--no-auth)
fi
if [ "$mode" = auth ]; then
  names=(); for ((i = 0; i < ${#configs[@]}; i++)); do names+=("sn$i"); done
  "$DEPLOY_DIR/gen-keys.sh" "$work/keys" "${names[@]}" >/dev/null
fi

# launchers: each writes its PID ($$ survives the exec) and becomes the Flower process
saved_env=""
for var in FLTP_DATA_HOME FLTP_RUNS_HOME OMP_NUM_THREADS FLWR_BIN_DIR; do
  [ -n "${!var:-}" ] && saved_env+="export $var=$(printf %q "${!var}")"$'\n'
done
launcher() {  # name, script, args...
  local name="$1" script="$2"; shift 2
  { echo "#!/usr/bin/env bash"; echo "$saved_env"; echo "echo \$\$ > $(printf %q "$work/pids/$name.pid")"
    printf 'exec %q' "$DEPLOY_DIR/$script"; printf ' %q' "$@"; echo; } > "$work/launch/$name.sh"
  chmod +x "$work/launch/$name.sh"
}
start() { setsid "$work/launch/$1.sh" >> "$work/logs/$1.log" 2>&1 < /dev/null & }

launcher superlink superlink.sh "${link_args[@]}"
start superlink
for ((t = 0; t < 120; t++)); do (echo > "/dev/tcp/127.0.0.1/$port") 2>/dev/null && break; sleep 0.5; done
(echo > "/dev/tcp/127.0.0.1/$port") 2>/dev/null || die "SuperLink did not open $addr in 60 s; see $work/logs/superlink.log"
echo "$addr" > "$work/superlink.addr"

# the CLI user's connection (its own Flower home)
{ echo "[superlink]"; echo "default = \"$conn\""; echo; echo "[superlink.$conn]"; echo "address = \"$addr\""
  if [ "$mode" = insecure ]; then echo "insecure = true"; else echo "root-certificates = \"$work/certs/ca.crt\""; fi
} > "$work/home-cli/config.toml"
cli() { FLWR_HOME="$work/home-cli" "$FLWR_BIN_DIR/flwr" "$@"; }

for ((i = 0; i < ${#configs[@]}; i++)); do
  node_args=(--home "$work/home-sn$i" --superlink "$addr" "${node_tls[@]}" --port "$(free_port)"
             --node-config "${configs[$i]}" "${cold[@]}")
  if [ "$mode" = auth ]; then
    cli supernode register "$work/keys/sn$i.pub" "$conn" > "$work/logs/register-sn$i.log" 2>&1 \
      || die "registering $work/keys/sn$i.pub failed: $(tail -3 "$work/logs/register-sn$i.log")"
    node_args+=(--key "$work/keys/sn$i")
  fi
  launcher "sn$i" supernode.sh "${node_args[@]}"
  start "sn$i"
done

if [ "$wait_s" -gt 0 ]; then
  want="${#configs[@]}"; online=0
  for ((t = 0; t < wait_s; t += 2)); do
    online="$(cli supernode list "$conn" --format json 2>/dev/null | "$py" -c \
      'import json,sys; print(sum(x["status"]=="online" for x in json.load(sys.stdin).get("nodes",[])))' 2>/dev/null || echo 0)"
    [ "$online" -ge "$want" ] && break
    sleep 2
  done
  [ "$online" -ge "$want" ] || die "only $online of $want SuperNodes online after ${wait_s}s; see $work/logs/"
fi
echo "up: SuperLink $addr ($mode), ${#configs[@]} SuperNode(s); pids in $work/pids"
echo "run: FLWR_HOME=$work/home-cli flwr run . $conn --stream --run-config '...'"
echo "down: $DEPLOY_DIR/down.sh -w $work"
