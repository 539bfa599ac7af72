"""A tiny ClientApp that answers the FLTP message protocol for a numpy linear-regression model (no HiVT, no
torch): shows that the strategies in `fltp_flower.strategies` work with any model (docs/strategies.md).

Client `c` (= its partition id) holds y = x·W_TRUE + B_TRUE + noise with inputs of scale 0.5 (c + 1) and noise
of std 0.1 + 0.3 (3 - c): larger ids have wider inputs (higher complexity, higher loss under a zero model),
smaller ids noisier targets (higher loss near the optimum). The complexity protocol needs 4 raw features per
example in the ranges of SPEC §5's (t, v, d, λ) (the server checks them, strategies/reports.py); this app maps
|x| onto them, so wider inputs mean higher complexity, and reports κ̄_c with the package's `complexity`.
"""

from __future__ import annotations

import math
import time

import numpy as np
from flwr.app import Array, ArrayRecord, ConfigRecord, Context, Message, MetricRecord, RecordDict
from flwr.clientapp import ClientApp

from fltp_flower import protocol as P
from fltp_flower import wire
from fltp_flower.data.complexity import NormConstants, complexity

DIM = 4
W_TRUE = np.array([1.0, -2.0, 0.5, 3.0])
B_TRUE = 0.5
SCALE = 9  # κ's normalisation scale s (SPEC §5)

app = ClientApp()


def client_data(client_id: int) -> tuple[np.ndarray, np.ndarray]:
    """(x (n, DIM), y (n,)) of one client; a pure function of its id."""
    rng = np.random.default_rng(100 + client_id)
    n = 20 + 10 * client_id
    x = rng.normal(scale=0.5 * (client_id + 1), size=(n, DIM))
    y = x @ W_TRUE + B_TRUE + rng.normal(scale=0.1 + 0.3 * (3 - client_id), size=n)
    return x, y


def initial_arrays() -> ArrayRecord:
    return ArrayRecord({"w": Array(np.zeros(DIM, np.float32)), "b": Array(np.zeros(1, np.float32))})


def unpack(arrays: ArrayRecord) -> tuple[np.ndarray, float]:
    state = wire.unpack(arrays)  # the strategies send the weights packed (one Array per dtype)
    return state["w"].astype(np.float64), float(state["b"][0])


def mse(w: np.ndarray, b: float, x: np.ndarray, y: np.ndarray) -> float:
    return float(np.mean((x @ w + b - y) ** 2))


def local_train(w: np.ndarray, b: float, x: np.ndarray, y: np.ndarray, lr: float, epochs: int
                ) -> tuple[np.ndarray, float]:
    """`epochs` full-batch gradient steps on the MSE (deterministic, so a test can replay FedAvg)."""
    w = w.copy()
    for _ in range(epochs):
        residual = x @ w + b - y
        w, b = w - lr * 2.0 * x.T @ residual / len(y), b - lr * 2.0 * float(residual.mean())
    return w, b


def selection_values(w: np.ndarray, b: float, x: np.ndarray, y: np.ndarray) -> dict[str, float]:
    """loss (MSE), nll (Gaussian, unit variance) and au (residual variance) under (w, b)."""
    residual = x @ w + b - y
    loss = float(np.mean(residual**2))
    return {"loss": loss, "nll": 0.5 * math.log(2 * math.pi) + 0.5 * loss, "au": float(np.var(residual))}


def features(x: np.ndarray) -> np.ndarray:
    """(n, 4) raw complexity features (t, v, d, λ) of the examples: whole t in [0, 4], v >= 0, d in [0, 100],
    whole λ >= 1; each grows (d shrinks) with the size of one input."""
    a = np.abs(x)
    return np.stack([np.minimum(np.floor(a[:, 0]), 4.0), np.minimum(5.0 * a[:, 1], 70.0),
                     np.clip(100.0 - 20.0 * a[:, 2], 0.0, 100.0), 1.0 + np.minimum(np.floor(3.0 * a[:, 3]), 999.0)],
                    axis=1)


def kappa_mean(x: np.ndarray, fmin: np.ndarray, fmax: np.ndarray, s: int) -> float:
    """κ̄_c: the mean of κ = ¼ (t̃ + ṽ + (s − d̃) + λ̃) under the server's global min/max (SPEC §5)."""
    return float(complexity(features(x), NormConstants(np.asarray(fmin), np.asarray(fmax), s)).mean())


def _cid(context: Context) -> int:
    return int(context.node_config["partition-id"])


def _reply(msg: Message, metrics: dict, **records: object) -> Message:
    return Message(RecordDict({"metrics": MetricRecord(metrics), **records}), reply_to=msg)  # type: ignore[arg-type]


@app.query("describe")
def describe(msg: Message, context: Context) -> Message:
    cid = _cid(context)
    x, _ = client_data(cid)
    feats = features(x)
    return _reply(msg, {P.CLIENT_ID: cid, P.NUM_EXAMPLES: len(x),
                        P.FEATURE_MIN: [float(v) for v in feats.min(axis=0)],
                        P.FEATURE_MAX: [float(v) for v in feats.max(axis=0)]},
                  config=ConfigRecord({P.CITY: "toy"}))


@app.query("complexity")
def mean_complexity(msg: Message, context: Context) -> Message:
    cid = _cid(context)
    x, _ = client_data(cid)
    cfg = msg.content["config"]
    kappa = kappa_mean(x, np.array(cfg[P.FEATURE_MIN]), np.array(cfg[P.FEATURE_MAX]), int(cfg[P.SCALE]))
    return _reply(msg, {P.CLIENT_ID: cid, P.KAPPA_MEAN: kappa})


@app.query("values")
def values(msg: Message, context: Context) -> Message:
    cid = _cid(context)
    x, y = client_data(cid)
    keys = [k for k in str(msg.content["config"][P.KEYS]).split(",") if k]
    got = selection_values(*unpack(msg.content["arrays"]), x, y)
    return _reply(msg, {P.CLIENT_ID: cid, P.NUM_EXAMPLES: len(x), **{k: got[k] for k in keys}})


@app.train()
def train(msg: Message, context: Context) -> Message:
    start = time.monotonic()
    cid = _cid(context)
    x, y = client_data(cid)
    cfg = msg.content["config"]
    w, b = local_train(*unpack(msg.content["arrays"]), x, y, float(cfg["lr"]), int(cfg["local-epochs"]))
    arrays = wire.pack_like({"w": w.astype(np.float32), "b": np.array([b], np.float32)}, msg.content["arrays"])
    return _reply(msg, {P.CLIENT_ID: cid, P.NUM_EXAMPLES: len(x), P.LOSS: mse(w, b, x, y),
                        P.DURATION: time.monotonic() - start}, arrays=arrays)
