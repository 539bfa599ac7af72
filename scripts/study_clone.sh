#!/usr/bin/env bash
# Run the studies from a clone of this checkout and bring each finished cell log back here, one commit each.
#
#   scripts/study_clone.sh start CLONE [STUDY ...]   clone (or update) CLONE from this checkout's HEAD and run the
#                                                    studies there one after the other in the background
#   scripts/study_clone.sh sync CLONE                copy CLONE's finished cell logs that are not here yet, commit
#   scripts/study_clone.sh stop CLONE                end the background loop (its study stops its SuperLink; the
#                                                    run in progress goes on from its last round at the next
#                                                    start if the code is the same, else it starts afresh)
#
# Why a clone: `flwr run` bundles the app folder, and commits or edits here must not change the code of a run
# in progress. Logs: experiments/<study>/<size>/<cell>/seed<k>-<key>.{mcap,csv}; a log appears only once its
# run finished (written atomically), so `sync` can run at any time.
# Environment: SIZE (default small), KEEP_MODELS=DIR (keep each final model there), PARALLEL=N (runs at once,
# `fltp experiment run --parallel`), CELLS=a,b (only these cells: `--cells`, for one study), VENV (default .venv here),
# FLTP_RUNS_HOME (default CLONE-runs, beside the clone: a run in progress keeps its checkpoints on the same disk as
# the clone, so a later `start` of the same code resumes it even on a machine whose home folder was reset),
# KEEP_CODE=1 (start without updating the clone: the run in progress resumes, as it needs the code it began with).
set -euo pipefail
cmd=${1:?start|sync|stop}; clone=$(realpath -m "${2:?CLONE folder}"); shift 2
main=$(cd "$(dirname "$0")/.." && pwd)
pidfile="$clone.pid"
venv=${VENV:-$main/.venv}

case "$cmd" in
start)
  if [ -e "$pidfile" ] && kill -0 "$(cat "$pidfile")" 2>/dev/null; then echo "already running: PID $(cat "$pidfile")"; exit 1; fi
  if [ -d "$clone/.git" ] && [ -n "${KEEP_CODE:-}" ]; then
    echo "keeping the clone's code at $(git -C "$clone" rev-parse --short HEAD) (KEEP_CODE): its run in progress resumes"
  elif [ -d "$clone/.git" ]; then
    git -C "$clone" fetch -q "$main" HEAD && git -C "$clone" reset -q --hard FETCH_HEAD
  else
    git clone -q "$main" "$clone"
  fi
  studies=${*:-"fl-vs-local complexity-grid beyond f1 nu uncertainty mixture"}
  cd "$clone"
  export FLTP_RUNS_HOME=${FLTP_RUNS_HOME:-$clone-runs}
  export PYTHONPATH="$clone" FLWR_TELEMETRY_ENABLED=0 FLWR_DISABLE_UPDATE_CHECK=1 \
    FLWR_DISABLE_RUNTIME_DEPENDENCY_INSTALLATION=1 RAY_ACCEL_ENV_VAR_OVERRIDE_ON_ZERO=0 PATH="$venv/bin:$PATH"
  keep=${KEEP_MODELS:+--keep-models $KEEP_MODELS}; only=${CELLS:+--cells $CELLS}
  nohup sh -c "for s in $studies; do fltp experiment run \$s --size ${SIZE:-small} --parallel ${PARALLEL:-1} $keep $only || exit 1; done" \
    > "$clone.log" 2>&1 &
  echo $! > "$pidfile"
  echo "started PID $(cat "$pidfile") in $clone (log $clone.log): $studies"
  ;;
sync)
  cd "$clone/experiments"
  find . \( -name 'seed*.mcap' -o -name 'seed*.csv' \) | sort | while read -r f; do
    f=${f#./}
    [ -e "$main/experiments/$f" ] && continue
    mkdir -p "$main/experiments/$(dirname "$f")"
    cp "$f" "$main/experiments/$f.tmp" && mv "$main/experiments/$f.tmp" "$main/experiments/$f"
    study=${f%%/*}; rest=${f#*/}; size=${rest%%/*}; rest=${rest#*/}
    git -C "$main" add "experiments/$f" && git -C "$main" commit -qm "$study/$size: $rest" && echo "committed $f"
  done
  ;;
stop)
  pid=$(cat "$pidfile")
  for child in $(pgrep -P "$pid" || true); do kill "$child" 2>/dev/null || true; done  # the running `fltp`
  kill "$pid" 2>/dev/null || true
  rm -f "$pidfile"
  echo "stopped PID $pid and its study"
  ;;
*) echo "unknown command $cmd (start|sync|stop)"; exit 2 ;;
esac
