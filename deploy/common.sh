# Sourced by the deploy/ scripts: environment every Flower process of this project runs with.
export FLWR_TELEMETRY_ENABLED=0                       # no telemetry events to flower.ai
export FLWR_DISABLE_UPDATE_CHECK=1                    # no update check
export FLWR_DISABLE_RUNTIME_DEPENDENCY_INSTALLATION=1 # no `uv sync` of the app's dependencies per run
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
export FLWR_PRIVATE_MAX_CONCURRENT_OBJ_PULLS="${FLWR_PRIVATE_MAX_CONCURRENT_OBJ_PULLS:-16}"  # objects (arrays) moved
export FLWR_PRIVATE_MAX_CONCURRENT_OBJ_PUSHES="${FLWR_PRIVATE_MAX_CONCURRENT_OBJ_PUSHES:-16}"  # at once; Flower: 2
export FLWR_SUPEREXEC_TASK_POLL_INTERVAL="${FLWR_SUPEREXEC_TASK_POLL_INTERVAL:-0.1}"  # Flower's SuperExec: 1 s by default
DEPLOY_DIR="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
# The Flower executables: from $FLWR_BIN_DIR, else the active venv / PATH.
FLWR_BIN_DIR="${FLWR_BIN_DIR:-$(dirname "$(command -v flower-superlink || echo /nonexistent/flower-superlink)")}"

die() { echo "error: $*" >&2; exit 2; }
need_bin() { [ -x "$FLWR_BIN_DIR/$1" ] || die "$1 not found in $FLWR_BIN_DIR (activate the venv or set FLWR_BIN_DIR)"; }
