# Two commands do all set-up on a fresh machine: `make run` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
export FLWR_TELEMETRY_ENABLED=0
export FLWR_DISABLE_UPDATE_CHECK=1
export FLWR_DISABLE_RUNTIME_DEPENDENCY_INSTALLATION=1
export RAY_ACCEL_ENV_VAR_OVERRIDE_ON_ZERO=0
export PATH := $(CURDIR)/$(VENV)/bin:$(PATH)

.PHONY: install run stop test test-fast clean

$(BIN)/fltp: pyproject.toml
	@$(PY) -c 'import sys; sys.exit("fltp-flower needs Python >= 3.11 (flwr 1.42): try make PY=python3.11 ...") if sys.version_info < (3, 11) else None'
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[dev]'
	touch $(BIN)/fltp

install: $(BIN)/fltp

# The main job: a federated FLTP-DR simulation on the built-in synthetic city: 10 simulated vehicles, 3 trained
# per round (1 by complexity, 2 by loss), starting from a deliberately early HiVT-64 checkpoint so that the rounds
# visibly improve it (3 local epochs at lr 3e-3 each round); 2 ClientApps at a time on 2 cores (one CPU each).
run: install
	$(BIN)/flwr run . --stream --run-config 'init="builtin:hivt-64-early" lr=0.003 local-epochs=3' \
		--federation-config 'num-supernodes=10 client-resources-num-cpus=1'

# `flwr run` leaves its local SuperLink running; end it (and its children) by PID.
stop:
	@pids=$$(ps -eo pid=,args= | awk '/flower-superlink/ && /--port 39091/ && !/awk/ {print $$1}'); \
	if [ -n "$$pids" ]; then kill $$pids && echo "stopped local SuperLink $$pids"; else echo "no local SuperLink running"; fi

test: install
	$(BIN)/python -m pytest -q

test-fast: install
	$(BIN)/python -m pytest -q -m 'not slow'

clean:
	rm -rf $(VENV) outputs
