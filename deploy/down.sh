#!/usr/bin/env bash
# Stop what deploy/up.sh started, by the PIDs in WORKDIR/pids/*.pid (SuperNodes first, then the SuperLink).
# Each PID and all its descendants (SuperExec, ClientApp/ServerApp processes: some run in their own session)
# are collected before any signal, then stopped.
# A PID whose process is no longer a Flower process (stale file, PID reused) is not signalled.
#
# Usage: deploy/down.sh [-w WORKDIR] [--timeout SECONDS]    (default WORKDIR /tmp/fltp-loopback-$USER, 15 s)
set -uo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/common.sh"
work="/tmp/fltp-loopback-${USER:-$(id -un)}"; timeout=15
while [ $# -gt 0 ]; do
  case "$1" in
    -w) work="$2"; shift 2 ;;
    --timeout) timeout="$2"; shift 2 ;;
    *) die "unknown argument '$1' (see the header of $0)" ;;
  esac
done
[ -d "$work/pids" ] || { echo "nothing to stop in $work"; exit 0; }
alive() { kill -0 "$1" 2>/dev/null && ! grep -q '^State:[[:space:]]*Z' "/proc/$1/status" 2>/dev/null; }
is_flower() { tr '\0' ' ' < "/proc/$1/cmdline" 2>/dev/null | grep -q 'flower-super'; }
signal() {  # sig pid: the whole group when pid leads one, else the process
  if [ "$(ps -o pgid= -p "$2" 2>/dev/null | tr -d ' ')" = "$2" ]; then kill "-$1" -- "-$2" 2>/dev/null
  else kill "-$1" "$2" 2>/dev/null; fi
}
descendants() {  # pid -> its child PIDs, recursively (read before signalling: orphans get reparented)
  local child
  for child in $(ps -o pid= --ppid "$1" 2>/dev/null); do echo "$child"; descendants "$child"; done
}
stop_files() {
  local pids=() f pid
  for f in "$@"; do
    [ -e "$f" ] || continue
    pid="$(cat "$f")"
    if [[ "$pid" =~ ^[0-9]+$ ]] && is_flower "$pid"; then
      local tree=($(descendants "$pid"))
      signal TERM "$pid"; [ "${#tree[@]}" -gt 0 ] && kill -TERM "${tree[@]}" 2>/dev/null
      pids+=("$pid" "${tree[@]}")
    else echo "skip $f: process $pid is not running (or not Flower)"; fi
    rm -f "$f"
  done
  local t=0
  while [ "${#pids[@]}" -gt 0 ] && [ "$t" -lt $((timeout * 5)) ]; do
    local alive=(); for pid in "${pids[@]}"; do alive "$pid" && alive+=("$pid"); done
    pids=("${alive[@]+"${alive[@]}"}"); [ "${#pids[@]}" -gt 0 ] && sleep 0.2; t=$((t + 1))
  done
  for pid in "${pids[@]+"${pids[@]}"}"; do echo "SIGKILL $pid"; kill -KILL "$pid" 2>/dev/null; done
}
stop_files "$work"/pids/sn*.pid "$work"/pids/[!s]*.pid
stop_files "$work"/pids/superlink.pid
echo "down: $work"
