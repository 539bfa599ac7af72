"""The app's real ClientApp handlers on the tiny built-in city, whatever run config the simulation engine gives
(`flwr.simulation.run_simulation` passes none): a mod sets the client-side keys before each handler runs, so one
in-process simulation can serve several server configurations (tests/strategies/test_aggregators_simulation.py)."""

from __future__ import annotations

from flwr.app import Context, Message
from flwr.clientapp import ClientApp
from flwr.clientapp.typing import ClientAppCallable

from fltp_flower.clientapp import app as real

CLIENT_CONFIG = {"data": "synthetic:tiny", "model": "hivt-64", "batch-size": 16, "local-epochs": 1, "lr": 0.003,
                 "val-size": 8,
                 "seed": 7}


def _tiny_city(msg: Message, context: Context, call_next: ClientAppCallable) -> Message:
    """The handler sees the tiny city's run config (Flower refuses a changed `context.run_config`: a copy)."""
    tiny = Context(run_id=context.run_id, node_id=context.node_id, node_config=context.node_config,
                   state=context.state, run_config={**context.run_config, **CLIENT_CONFIG})
    return call_next(msg, tiny)


app = ClientApp(mods=[_tiny_city])
app.query("describe")(real.describe)
app.query("complexity")(real.mean_complexity)
app.query("values")(real.values)
app.train()(real.train)
app.evaluate()(real.local_evaluate)
