"""Where data and outputs live, and the typed run config parsed once from Flower's `context.run_config`."""

from __future__ import annotations

import os
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any


def data_home() -> Path:
    """Root for generated data, caches and manifests: $FLTP_DATA_HOME or ~/.cache/fltp-flower."""
    return Path(os.environ.get("FLTP_DATA_HOME", Path.home() / ".cache" / "fltp-flower")).expanduser()


def runs_home() -> Path:
    """Default parent of run outputs: $FLTP_RUNS_HOME or ~/fltp-runs (never inside the app folder)."""
    return Path(os.environ.get("FLTP_RUNS_HOME", Path.home() / "fltp-runs")).expanduser()


@dataclass(frozen=True)
class RunConfig:
    """The app's `[tool.flwr.app.config]` keys (kebab-case there, snake_case here)."""

    strategy: str = "fltp-dr"
    model: str = "hivt-64"
    num_server_rounds: int = 5
    f1: float = 0.3
    f2: float = 1.0
    nu: int = 1
    local_epochs: int = 1
    batch_size: int = 16
    lr: float = 5e-4
    weight_decay: float = 1e-4
    dropout: float = 0.1
    seed: int = 0
    data: str = "synthetic:default"  # "synthetic:<preset>" or an Argoverse-format root directory
    manifest: str = ""  # explicit manifest path; "" = build (once) from data, alpha, seed
    alpha: float = 0.5  # Dirichlet concentration; <= 0 means IID
    val_size: int = 60
    eval_interval: int = 1
    output_dir: str = ""  # "" = <runs_home>/<run id>
    round_timeout: float = 600.0
    max_update_norm: float = 0.0  # reject client updates whose change exceeds this L2 norm (0 = no bound)
    num_clients: int = 0  # clients to wait for before round 1 (0 = the manifest's, or the nodes online)
    max_staleness: int = 0  # FLTP-DR: reuse a client's loss for up to this many rounds (0 = query all)
    max_in_flight: int = 0  # messages of a phase in flight at once: 0 = auto (simulation 2 per CPU), < 0 = all
    record_scenes: int = 6  # validation scenes drawn in the run's Rerun recording (E/M/H in turn)
    resume: str = ""  # a previous run's output folder: continue after its last completed round
    bind_node_keys: bool = False  # SuperNode auth: a client id is accepted only from the key it registered with
    init: str = ""  # the initial global model: "" = random (seeded), a checkpoint path, or "builtin:<model>"
    aggregation: str = "fedavg"  # "fedavg" (weights K_c) or "hajek" (K_c / π_c; docs/experiments.md)
    aggregator: str = "fedavg"  # Flower's strategy that combines the updates (strategies/aggregators.py)
    aggregator_args: str = ""  # its keyword arguments, "name=value,..." (e.g. "beta=0.2" for fedtrimmedavg)
    dp: str = "none"  # "none" | "server-fixed" | "client-fixed": Flower's fixed-clipping DP wrapper
    dp_clip_norm: float = 1.0  # DP clipping norm of each update's change (L2)
    dp_noise_multiplier: float = 0.0  # DP Gaussian noise: stdv = multiplier x clip norm / k1 on the mean
    dp_delta: float = 1e-5  # DP: the delta at which the accountant reports epsilon
    dp_max_epsilon: float = 0.0  # DP: stop before a round would take epsilon past this; 0 = no limit
    dp_secret_noise: bool = False  # DP: noise from the OS's entropy, not the run seed (deployment; not reproducible)
    mixture: str = ""  # training mixture "p_H,p_M,p_E" of the clients' data (paper Panel A); "" = all of it
    mixture_size: int = 0  # scenes the mixture draws; 0 = the largest its shares allow
    loss_sample: int = 0  # selection values over a fixed, seeded sample of this many of a client's scenes; 0 = all
    # operator identity (issue 27)
    node_ids: str = ""  # operator's "client_id,key" file (strategies/identity.py): id from SuperNode key; "" = off
    # privacy of what selection reveals (fltp_flower/report_privacy.py, docs/threat-model.md §6)
    norm: str = "federated"  # "federated" (clients report raw feature min/max) | "public" (fixed public bounds)
    report_epsilon: str = ""  # ε of each loss / κ̄_c report (client-side Laplace noise); "" or 0 = no noise
    loss_clip: float = 10.0  # with report-epsilon: a reported loss is clipped to [0, loss-clip] (the sensitivity)
    attack: str = ""  # simulated poisoning: "" (none) | "sign-flip" | "scale-to-target" (clientapp/faults.py)
    attack_clients: str = ""  # the attacking client ids, comma-separated ("0,3")
    attack_scale: float = 1.0  # s of the attack: g − s·(t − g) (sign-flip) or g + s·(0 − g) (scale-to-target)

    def mixture_tuple(self) -> tuple[float, float, float] | None:
        """`mixture` as (p_H, p_M, p_E), None when empty; ValueError naming the key when malformed."""
        if not self.mixture.strip():
            return None
        try:
            parts = tuple(float(x) for x in self.mixture.split(","))
        except ValueError:
            parts = ()
        if len(parts) != 3 or any(x < 0 for x in parts) or abs(sum(parts) - 1.0) > 1e-6:
            raise ValueError(f"run-config mixture must be three shares p_H,p_M,p_E >= 0 summing to 1, "
                             f"got {self.mixture!r}")
        return parts  # type: ignore[return-value]

    def mixture_scenes(self) -> int | None:
        """`mixture-size` as a scene count, None for 0 (the largest the shares allow); ValueError naming the key
        when negative or set without a `mixture`."""
        if self.mixture_size < 0 or (self.mixture_size > 0 and self.mixture_tuple() is None):
            raise ValueError(f"run-config mixture-size must be 0 or a positive number of scenes with a mixture, "
                             f"got {self.mixture_size} (mixture {self.mixture!r})")
        return self.mixture_size or None

    @classmethod
    def from_flower(cls, run_config: dict[str, Any]) -> RunConfig:
        """Parse `context.run_config`; unknown keys are an error that lists the known ones."""
        known = {f.name: f for f in fields(cls)}
        values: dict[str, Any] = {}
        for key, value in run_config.items():
            name = key.replace("-", "_")
            if name not in known:
                raise ValueError(f"unknown run-config key {key!r}; known: {sorted(k.replace('_', '-') for k in known)}")
            kind = type(getattr(cls, name))
            values[name] = kind(value)
        return cls(**values)
