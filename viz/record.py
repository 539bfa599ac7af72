"""A Rerun recording of one trained model on validation scenes: `fltp viz record WEIGHTS -o DIR`.

A run's own `recording.rrd` follows its global model round by round; this one shows a finished model (a run's
`final_model.pt`, a study's kept model, or a `fltp train-central` checkpoint) on the validation scenes of the
federated runs with the same data, seed and validation size, with its metrics beside constant velocity's.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from fltp_flower.data.errors import DataError

if TYPE_CHECKING:
    import torch

    from fltp_flower.models.registry import ModelFamily


def load_weights(path: Path, model: str | None) -> tuple[ModelFamily, torch.nn.Module]:
    """(family, model) from an fltp checkpoint (it names its model) or a plain state dict (`model` names it).
    DataError naming the file when it is unreadable, names no model, or the weights do not fit."""
    from fltp_flower.central import fit_weights, load_checkpoint, read_checkpoint_file
    from fltp_flower.models.registry import model_family

    state = read_checkpoint_file(path)
    if isinstance(state, dict) and isinstance(state.get("model_name"), str):
        return load_checkpoint(path, model_family)
    if model is None:
        raise DataError(path, "a plain state dict (e.g. final_model.pt): say which model with --model")
    try:
        family = model_family(model)
    except (KeyError, ValueError) as exc:
        raise DataError(path, f"unknown model {model!r} ({exc})") from None
    return family, fit_weights(path, family, state)


def record_model(weights: Path, out: Path, *, model: str | None, data: str, val_size: int, seed: int,
                 manifest: Path | None, count: int, strata: Sequence[str], label: int = 0,
                 scenes: Sequence[str] = ()) -> Path:
    """`out/recording.rrd`: `count` validation scenes of the chosen strata (E/M/H in turn, shuffled by
    `seed`, as a run's recording picks them) or the validation scenes named in `scenes` (seq ids, in that
    order), the model's predicted modes at time `label` on the round timeline, and its metrics and constant
    velocity's (`cv/…`) as the metric panels' points there."""
    from fltp_flower.corpus import central_data
    from fltp_flower.evaluation import model_and_cv_metrics
    from fltp_flower.recording.rerun_log import RerunRecorder, record_round
    from fltp_flower.recording.rerun_scenes import pick_scenes, scene_view_from_sample

    family, net = load_weights(weights, model)
    corpus, _, val_ids, val_strata = central_data(data, manifest, None, val_size, seed)
    metrics, cv, val, kept_strata = model_and_cv_metrics(corpus, family, net, val_ids, val_strata)
    if scenes:
        index = {str(s["seq_id"]): i for i, s in enumerate(val)}
        missing = [s for s in scenes if s not in index]
        if missing:
            raise DataError(Path(data), f"scenes {missing} are not in this validation set (seed {seed}, "
                            f"{len(val)} scenes)")
        picked = [index[s] for s in scenes]
    else:
        wanted = [i for i, s in enumerate(kept_strata) if s in set(strata)]
        if not wanted:
            raise DataError(Path(data), f"no validation scene in strata {list(strata)}")
        picked = [wanted[i] for i in pick_scenes([val[i] for i in wanted], [kept_strata[i] for i in wanted],
                                                 count, seed)]
    views = [scene_view_from_sample(val[i], kept_strata[i]) for i in picked]
    recorder = RerunRecorder(out / "recording.rrd", views, recording_id=f"{weights.stem}-{label}")
    try:
        shown = {k: float(v) for k, v in metrics.items() if "/" not in k}
        shown.update({f"cv/{k}": float(v) for k, v in cv.items() if "/" not in k})
        record_round(recorder, family, net, [val[i] for i in picked], label, metrics=shown)
    finally:
        recorder.close()
    return out / "recording.rrd"
