#!/usr/bin/env bash
# Start a Flower SuperLink (Fleet + Control + Runtime APIs on one HTTPS port) in the foreground (exec).
#
# Usage: deploy/superlink.sh --home DIR [--host 127.0.0.1] [--port 9300] [--certs DIR] [--database FILE]
#                            [--no-auth] [--insecure]
#   --home DIR   this SuperLink's Flower home (FLWR_HOME; also its state DB and the ServerApp's cwd)
#   --certs DIR  holds ca.crt, server.pem, server.key from deploy/gen-certs.sh (required unless --insecure)
#   --host       interface to listen on: 127.0.0.1 for one-machine tests, the machine's address (or 0.0.0.0)
#                for real SuperNodes -- its name/IP must be a SAN of server.pem
#   --database   keep the SuperLink state (registered keys, runs) in this SQLite file across restarts; default:
#                in memory. Seen on a heavily loaded 2-core box: "sqlite3.OperationalError: database is locked"
#                -> HTTP 500 on push-object/heartbeat -> lost replies and nodes marked offline; use it on a
#                machine with headroom.
#   --no-auth    accept any SuperNode (default: only SuperNodes whose key was registered)
#   --insecure   plain HTTP, no authentication: LOCAL TESTING ONLY
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/common.sh"
home=""; host="127.0.0.1"; port="9300"; certs=""; database=""; auth=1; insecure=0
while [ $# -gt 0 ]; do
  case "$1" in
    --home) home="$2"; shift 2 ;;
    --host) host="$2"; shift 2 ;;
    --port) port="$2"; shift 2 ;;
    --certs) certs="$2"; shift 2 ;;
    --database) database="$2"; shift 2 ;;
    --no-auth) auth=0; shift ;;
    --insecure) insecure=1; shift ;;
    *) die "unknown argument '$1' (see the header of $0)" ;;
  esac
done
[ -n "$home" ] || die "--home DIR is required"
need_bin flower-superlink
mkdir -p "$home"; home="$(cd "$home" && pwd)"
args=(--host "$host" --port "$port" --disable-runtime-dependency-installation)
[ -n "$database" ] && args+=(--database "$database")
if [ "$insecure" = 1 ]; then
  echo "WARNING: insecure SuperLink (no TLS, no SuperNode authentication) -- local testing only" >&2
  args+=(--insecure)
else
  [ -n "$certs" ] || die "--certs DIR is required for TLS (or pass --insecure for a local test)"
  for f in ca.crt server.pem server.key; do [ -r "$certs/$f" ] || die "$certs/$f missing (run deploy/gen-certs.sh)"; done
  certs="$(cd "$certs" && pwd)"
  args+=(--ssl-ca-certfile "$certs/ca.crt" --ssl-certfile "$certs/server.pem" --ssl-keyfile "$certs/server.key")
  [ "$auth" = 1 ] && args+=(--enable-supernode-auth)
fi
export FLWR_HOME="$home"
cd "$home"   # the ServerApp runs with the SuperLink's cwd
exec "$FLWR_BIN_DIR/flower-superlink" "${args[@]}"
