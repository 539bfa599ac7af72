"""fltp-flower ClientApp: a vehicle that trains the forecaster on its own scenes and answers selection queries.

Handlers: `train`, `evaluate`, `query.describe` (raw complexity-feature min/max; none under `norm = "public"`),
`query.complexity` (κ̄_c under the global constants), `query.values` (NLL / AU / loss under the sent weights).
Only weights and scalars leave. With `report-epsilon` the loss and κ̄_c reports carry Laplace noise drawn here
(fltp_flower/report_privacy.py).
"""

from __future__ import annotations

import numpy as np
import torch
from flwr.app import ConfigRecord, Context, Message, MetricRecord, RecordDict
from flwr.clientapp import ClientApp
from flwr.supercore.differential_privacy import KEY_CLIPPING_NORM, compute_clip_model_update

from fltp_flower import protocol as P
from fltp_flower import wire
from fltp_flower.clientapp.data import ClientData, limit_threads, load_client_data
from fltp_flower.clientapp.faults import injectable
from fltp_flower.config import RunConfig
from fltp_flower.data.complexity import NormConstants, complexity
from fltp_flower.flower_processes import quiet_flower_logs, ray_future_accelerator_default
from fltp_flower.report_privacy import (
    noise_seed,
    noisy_kappa,
    noisy_loss,
    norm_mode,
    public_features,
    query_bytes,
    report_noise,
)
from fltp_flower.strategies.aggregate import float_arrays
from fltp_flower.training import TrainConfig, default_device, evaluate, selection_values, train_local

ray_future_accelerator_default()  # before Flower's ray.init in this (driver) process: no Ray FutureWarning
quiet_flower_logs()  # in the Ray actor that loads this app: no "Manually terminating ClientAppActor" at the end
app = ClientApp()


def _setup(context: Context) -> tuple[RunConfig, ClientData]:
    limit_threads()
    cfg = RunConfig.from_flower(dict(context.run_config))
    return cfg, load_client_data(dict(context.node_config), cfg, int(context.run_id))


def _model(data: ClientData, cfg: RunConfig, msg: Message) -> torch.nn.Module:
    """The model with the message's weights (packed or one Array per tensor; fltp_flower.wire)."""
    model = data.family.build(dropout=cfg.dropout)
    model.load_state_dict({k: torch.from_numpy(np.array(v)) for k, v in wire.unpack(msg.content["arrays"]).items()})
    return model.to(default_device())


def _reply(msg: Message, metrics: dict[str, int | float | list[float]], **records: object) -> Message:
    content = RecordDict({"metrics": MetricRecord(metrics), **records})  # type: ignore[arg-type]
    return Message(content, reply_to=msg)


def clip_update(trained: dict[str, np.ndarray], sent: dict[str, np.ndarray], clipping_norm: float) -> None:
    """Clip, in place, the update `trained - sent` of the floating-point tensors to L2 norm `clipping_norm`
    (over all of them together); integer buffers are left as trained."""
    keys = float_arrays(trained)
    new = [np.array(trained[k]) for k in keys]
    compute_clip_model_update(new, [np.asarray(sent[k], dtype=trained[k].dtype) for k in keys], clipping_norm)
    trained.update(zip(keys, new, strict=True))


def client_seed(seed: int, server_round: int, client_id: int) -> int:
    """The local-training seed of a client in a round: a pure function of (run seed, round, client id)."""
    return int(np.random.SeedSequence([seed, server_round, client_id]).generate_state(1)[0])


def query_sample(num_scenes: int, size: int, seed: int, client_id: int) -> np.ndarray | None:
    """The scenes (sorted indices) a client's selection values are computed on when `loss-sample` = `size` > 0:
    the same seeded draw of min(size, K_c) scenes in every round, a pure function of (run seed, client id).
    None (all scenes) when `size` <= 0 or covers them all."""
    if size <= 0 or size >= num_scenes:
        return None
    rng = np.random.default_rng(np.random.SeedSequence([seed, client_id, 0x5A4D]))
    return np.sort(rng.choice(num_scenes, size=size, replace=False))


@app.query("describe")
@injectable("describe")  # test-only fault injection (no-op without a `fault` node-config key)
def describe(msg: Message, context: Context) -> Message:
    """Client id, K_c and, under `norm = "federated"`, the per-feature min/max of the raw complexity features
    (no scene-level values; under "public" the server uses public bounds and no min/max leaves)."""
    cfg, data = _setup(context)
    metrics: dict[str, int | float | list[float]] = {P.CLIENT_ID: data.client_id, P.NUM_EXAMPLES: len(data.samples)}
    if norm_mode(cfg.norm) == "federated":
        metrics[P.FEATURE_MIN] = [float(x) for x in data.features.min(axis=0)]
        metrics[P.FEATURE_MAX] = [float(x) for x in data.features.max(axis=0)]
    return _reply(msg, metrics, config=ConfigRecord({P.CITY: data.city}))


@app.query("complexity")
@injectable("complexity")  # test-only fault injection (no-op without a `fault` node-config key)
def mean_complexity(msg: Message, context: Context) -> Message:
    """κ̄_c: the mean scene complexity under the server's global normalisation constants (SPEC §5); under
    `norm = "public"` of the features clipped to the public bounds; with `report-epsilon`, clipped to [0, s]
    and noised."""
    run, data = _setup(context)
    cfg = msg.content["config"]
    consts = NormConstants(np.array(cfg[P.FEATURE_MIN]), np.array(cfg[P.FEATURE_MAX]), int(cfg[P.SCALE]))
    features = public_features(data.features) if norm_mode(run.norm) == "public" else data.features
    kappa = float(complexity(features, consts).mean())
    noise = report_noise(run.report_epsilon, run.loss_clip)
    if noise is not None:
        asked = query_bytes([(k, np.asarray(cfg[k], np.float64).tobytes()) for k in (P.FEATURE_MIN, P.FEATURE_MAX,
                                                                                      P.SCALE)])
        kappa = noisy_kappa(kappa, noise, noise_seed(dict(context.node_config), run.seed), data.client_id, asked)
    return _reply(msg, {P.CLIENT_ID: data.client_id, P.KAPPA_MEAN: kappa})


@app.query("values")
@injectable("values")  # test-only fault injection (no-op without a `fault` node-config key)
def values(msg: Message, context: Context) -> Message:
    """The asked selection values (nll, au, loss) of the sent global model over this client's scenes."""
    cfg, data = _setup(context)
    keys = [k for k in str(msg.content["config"][P.KEYS]).split(",") if k]
    picked = query_sample(len(data.samples), cfg.loss_sample, cfg.seed, data.client_id)
    samples = data.samples if picked is None else [data.samples[i] for i in picked]
    got = selection_values(data.family, _model(data, cfg, msg), samples, cfg.batch_size)
    unknown = set(keys) - set(got)
    if unknown:
        raise ValueError(f"unknown selection value(s) {sorted(unknown)}; known: {sorted(got)}")
    noise = report_noise(cfg.report_epsilon, cfg.loss_clip)
    if noise is not None and "loss" in keys:  # only the loss is noised (docs/threat-model.md §6)
        asked = query_bytes((k, a.data) for k, a in msg.content["arrays"].items())
        got["loss"] = noisy_loss(got["loss"], noise, noise_seed(dict(context.node_config), cfg.seed), data.client_id,
                                 int(msg.content["config"][P.SERVER_ROUND]), asked)
    return _reply(msg, {P.CLIENT_ID: data.client_id, P.NUM_EXAMPLES: len(data.samples),
                        **{k: float(got[k]) for k in keys}})


@app.train()
@injectable("train")  # test-only fault injection (no-op without a `fault` node-config key)
def train(msg: Message, context: Context) -> Message:
    """ClientUpdate: E local epochs of AdamW from the global weights; returns weights + scalars. With the
    server's FedProx, its `proximal-mu` adds the proximal term; with client-side DP (`clipping_norm` in the
    config, sent by Flower's `DifferentialPrivacyClientSideFixedClipping`) the update of the float parameters
    is clipped to that L2 norm before it leaves (Flower's `compute_clip_model_update`, as its
    `fixedclipping_mod` does; the mod itself would also scale the packed uint8 layout)."""
    cfg, data = _setup(context)
    model = _model(data, cfg, msg)
    config = msg.content["config"]
    seed = client_seed(int(config[P.SEED]), int(config[P.SERVER_ROUND]), data.client_id)
    mu = float(config.get(P.PROXIMAL_MU, 0.0))  # type: ignore[arg-type]
    result = train_local(data.family, model, data.samples,
                         TrainConfig(cfg.local_epochs, cfg.batch_size, cfg.lr, cfg.weight_decay, proximal_mu=mu),
                         seed)
    trained = {k: v.detach().cpu().numpy() for k, v in model.state_dict().items()}
    if KEY_CLIPPING_NORM in config:
        clip_update(trained, wire.unpack(msg.content["arrays"]), float(config[KEY_CLIPPING_NORM]))  # type: ignore[arg-type]
    return _reply(msg, {P.CLIENT_ID: data.client_id, P.NUM_EXAMPLES: result.num_examples,
                        P.LOSS: float(result.loss), P.DURATION: float(result.duration_s)},
                  arrays=wire.pack_like(trained,
                                        msg.content["arrays"]))


@app.evaluate()
@injectable("evaluate")  # test-only fault injection (no-op without a `fault` node-config key)
def local_evaluate(msg: Message, context: Context) -> Message:
    """Metrics of the sent model on this client's own scenes."""
    cfg, data = _setup(context)
    metrics = evaluate(data.family, _model(data, cfg, msg), data.samples, cfg.batch_size)
    return _reply(msg, {P.CLIENT_ID: data.client_id, P.NUM_EXAMPLES: len(data.samples),
                        **{k: float(v) for k, v in metrics.items() if "/" not in k}})
