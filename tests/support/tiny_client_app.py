"""The app's real ClientApp handlers in an in-process simulation (`flwr.simulation.run_simulation`), which gives
the ClientApps no run config: a mod hands each handler the run config a real `flwr run` would, the one the test's
ServerApp is running now (written to the JSON file `$FLTP_TEST_RUN_CONFIG` before each configuration), so one
simulation can serve several configurations in turn (tests/strategies/test_aggregators_simulation.py)."""

from __future__ import annotations

import json
import os
from pathlib import Path

from flwr.app import Context, Message
from flwr.clientapp import ClientApp
from flwr.clientapp.typing import ClientAppCallable

from fltp_flower.clientapp import app as real

RUN_CONFIG_FILE = "FLTP_TEST_RUN_CONFIG"  # environment variable: the JSON file holding the current run config


def write_run_config(run_config: dict) -> None:
    """Make `run_config` the one the ClientApps see from their next message on (atomic replace)."""
    path = Path(os.environ[RUN_CONFIG_FILE])
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(run_config))
    os.replace(tmp, path)


def _current_run_config(msg: Message, context: Context, call_next: ClientAppCallable) -> Message:
    """Flower refuses a changed `context.run_config`: the handler gets a copy of the context with it replaced."""
    run_config = json.loads(Path(os.environ[RUN_CONFIG_FILE]).read_text())
    current = Context(run_id=context.run_id, node_id=context.node_id, node_config=context.node_config,
                      state=context.state, run_config=run_config)
    return call_next(msg, current)


app = ClientApp(mods=[_current_run_config])
app.query("describe")(real.describe)
app.query("complexity")(real.mean_complexity)
app.query("values")(real.values)
app.train()(real.train)
app.evaluate()(real.local_evaluate)
