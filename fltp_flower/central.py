"""Centralized training (the paper's "Centralized" and "Client 0 w/o FL" rows): cosine schedule, per-epoch
validation, atomic checkpoints with resume, a metrics CSV."""

from __future__ import annotations

import csv
import io
import os
import pickle
import zipfile
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from tqdm import tqdm

from fltp_flower.data.errors import DataError
from fltp_flower.data.files import atomic_write, atomic_write_text
from fltp_flower.models.registry import ModelFamily
from fltp_flower.training import default_device, evaluate, make_optimizer, run_epoch


@dataclass(frozen=True)
class CentralConfig:
    epochs: int = 8
    batch_size: int = 32
    lr: float = 5e-4
    weight_decay: float = 1e-4
    dropout: float = 0.1
    seed: int = 0
    t_max: int = 0  # cosine period in epochs; 0 = `epochs` (the official uses T_max = 64 = max_epochs)


def save_atomic(obj: object, path: Path) -> None:
    """torch.save through a temp file and a rename: never a half-written checkpoint."""
    atomic_write(path, lambda handle: torch.save(obj, handle))


def _append_row(path: Path, row: dict[str, float]) -> None:
    new = not path.exists()
    with path.open("a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(row))
        if new:
            writer.writeheader()
        writer.writerow(row)
        f.flush()
        os.fsync(f.fileno())


def _check_resumable(path: Path, state: dict, model_name: str, cfg: CentralConfig) -> None:
    """DataError naming `path` when its run had another model or settings (the number of epochs may grow when the
    cosine period stays the same)."""
    saved = state.get("config")
    if state.get("model_name") != model_name:
        raise DataError(path, f"cannot resume: a checkpoint of model {state.get('model_name')!r}, not {model_name!r}")
    if not isinstance(saved, dict):
        raise DataError(path, "cannot resume: the checkpoint records no training settings")
    period = saved.get("t_max") or saved.get("epochs")
    want = {k: v for k, v in asdict(cfg).items() if k not in ("epochs", "t_max")}
    differ = sorted(k for k, v in want.items() if saved.get(k) != v)
    if period != (cfg.t_max or cfg.epochs):
        differ.append("cosine period (t_max, else epochs)")
    if differ:
        raise DataError(path, f"cannot resume: this run has other settings ({', '.join(differ)})")


def _read_rows(path: Path) -> list[dict[str, str]]:
    """metrics.csv's rows; DataError naming the file when a row has no integer epoch."""
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    for i, row in enumerate(rows, 2):
        try:
            int(row.get("epoch") or "")
        except ValueError:
            raise DataError(path, f"line {i}: no epoch number ({row.get('epoch')!r})") from None
    return rows


def _last_row_metrics(path: Path) -> dict[str, float]:
    """The validation metrics of metrics.csv's last row (a resumed run that had nothing left to train)."""
    rows = _read_rows(path) if path.exists() else []
    if not rows:
        return {}
    return {k: float(v) for k, v in rows[-1].items() if k not in ("epoch", "lr", "train_loss") and v != ""}


def _keep_rows_up_to(path: Path, epochs: int) -> None:
    """Rewrite metrics.csv (atomically) with the rows of epochs 1..`epochs` only."""
    if not path.exists():
        return
    rows = _read_rows(path)
    kept = [r for r in rows if int(r["epoch"]) <= epochs]
    if len(kept) == len(rows):
        return
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=list(rows[0]))  # the same dialect as `_append_row`
    writer.writeheader()
    writer.writerows(kept)
    atomic_write_text(path, text.getvalue(), fsync=True)


def train_central(
    family: ModelFamily,
    train_samples: Sequence[dict],
    val_samples: Sequence[dict],
    val_strata: Sequence[str] | None,
    cfg: CentralConfig,
    out_dir: Path,
    resume: bool = False,
    progress: bool = True,
) -> dict[str, float]:
    """Train `family` on all `train_samples`; validate every epoch; write `out_dir/{last,best}.pt` and
    `out_dir/metrics.csv`. With `resume`, continue from `out_dir/last.pt` (model, optimiser, schedule, epoch).
    Returns the last epoch's validation metrics."""
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    device = default_device()
    model = family.build(dropout=cfg.dropout).to(device)
    optimizer = make_optimizer(model, cfg.lr, cfg.weight_decay)
    scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=cfg.t_max or cfg.epochs, eta_min=0.0)
    start_epoch, best = 0, float("inf")
    last_path, metrics_path = out_dir / "last.pt", out_dir / "metrics.csv"
    if resume and last_path.exists():
        state = read_checkpoint_file(last_path)  # DataError naming it when unreadable
        if not isinstance(state, dict):
            raise DataError(last_path, "cannot resume: not a train-central checkpoint")
        _check_resumable(last_path, state, family.name, cfg)
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        start_epoch, best = state["epoch"] + 1, state["best_minFDE"]
        if start_epoch > cfg.epochs:
            raise DataError(last_path, f"cannot resume: it is past epoch {cfg.epochs} already (epoch {start_epoch})")
        torch.set_rng_state(state["torch_rng"].cpu())
        if state.get("cuda_rng") is not None and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(state["cuda_rng"])
        _keep_rows_up_to(metrics_path, start_epoch)  # a row written after the checkpoint is made again
    elif metrics_path.exists():
        metrics_path.unlink()
    metrics: dict[str, float] = {}
    for epoch in range(start_epoch, cfg.epochs):
        bar = tqdm(total=len(train_samples), desc=f"epoch {epoch + 1}/{cfg.epochs}", disable=not progress)
        loss, _ = run_epoch(family, model, optimizer, train_samples, cfg.batch_size, cfg.seed + epoch, progress=bar)
        bar.close()
        scheduler.step()
        metrics = evaluate(family, model, val_samples, cfg.batch_size, val_strata)
        row = {"epoch": epoch + 1, "lr": scheduler.get_last_lr()[0], "train_loss": loss, **metrics}
        _append_row(metrics_path, row)
        if progress:
            print(f"epoch {epoch + 1}: loss {loss:.3f} minADE {metrics['minADE']:.3f} minFDE {metrics['minFDE']:.3f}")
        state = {
            "model": model.state_dict(),
            "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(),
            "epoch": epoch,
            "best_minFDE": min(best, metrics["minFDE"]),
            "torch_rng": torch.get_rng_state(),
            "cuda_rng": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
            "model_name": family.name,
            "config": asdict(cfg),
        }
        if metrics["minFDE"] < best:  # best.pt first: a kill between the two saves redoes the epoch, and both
            best = metrics["minFDE"]
            save_atomic({"model": model.state_dict(), "model_name": family.name, "epoch": epoch}, out_dir / "best.pt")
        save_atomic(state, last_path)
    return metrics or _last_row_metrics(metrics_path)


UNREADABLE_ERRORS = (RuntimeError, EOFError, ValueError, OSError, KeyError, IndexError, AttributeError, ImportError,
               pickle.UnpicklingError, zipfile.BadZipFile)  # what torch.load raises, by the kind of damage


def read_checkpoint_file(path: Path) -> object:
    """The object saved in a checkpoint file (on the CPU, also when written on a GPU); DataError naming the file
    when it is missing, empty or unreadable (truncated, random bytes)."""
    if not path.is_file():
        raise DataError(path, "no such checkpoint file")
    if path.stat().st_size == 0:
        raise DataError(path, "empty file, not a checkpoint")
    try:
        return torch.load(path, weights_only=False, map_location="cpu")
    except UNREADABLE_ERRORS as exc:
        raise DataError(path, f"not a readable checkpoint (truncated or corrupt: {type(exc).__name__})") from None


def load_checkpoint(path: Path, family_of: object) -> tuple[ModelFamily, torch.nn.Module]:
    """A model from a `last.pt`/`best.pt` written here; `family_of(name)` gives its ModelFamily. DataError
    naming the file when it is missing, empty, unreadable (truncated, random bytes) or not such a checkpoint."""
    path = Path(path)
    name, weights = checkpoint_entries(path, read_checkpoint_file(path))
    try:
        family = family_of(name)  # type: ignore[operator]
    except (KeyError, ValueError) as exc:
        raise DataError(path, f"unknown model {name!r} ({exc})") from None
    return family, fit_weights(path, family, weights)


def checkpoint_entries(path: Path, state: object, bare_model: str | None = None) -> tuple[str, object]:
    """(model name, weights) of a checkpoint object read from `path`: a dict with `model_name` and `model`
    entries or, with `bare_model`, also a bare state_dict (a run's final_model.pt), taken as that model's.
    DataError naming `path` for anything else."""
    if isinstance(state, dict) and isinstance(state.get("model_name"), str) and "model" in state:
        return state["model_name"], state["model"]
    if bare_model is not None and isinstance(state, dict) and state and all(torch.is_tensor(v) for v in state.values()):
        return bare_model, state
    raise DataError(path, "not an fltp checkpoint (no model_name and model entries"
                    + (", and not a state_dict)" if bare_model is not None else ")"))


def fit_weights(path: Path, family: ModelFamily, weights: object) -> torch.nn.Module:
    """A `family` model (eval dropout) with `weights` loaded; DataError naming `path` when they do not fit."""
    model = family.build(dropout=0.0)
    try:
        model.load_state_dict(weights)  # type: ignore[arg-type]
    except (RuntimeError, TypeError, AttributeError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise DataError(path, f"weights do not fit {family.name}: {first}") from None
    return model
