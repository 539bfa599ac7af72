"""Global models a run can start from (the run config's `init`), and the checkpoints shipped with the package.

`init = ""` (the default, as in the paper) starts from a random initialisation drawn with `seed`. Otherwise it is
a checkpoint file — `fltp train-central`'s `best.pt`/`last.pt`, a run's `best_model.pt` or `final_model.pt` —
or `builtin:<model>` for a checkpoint shipped here (see README.md in this folder for how each was made).
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

from fltp_flower.data.errors import DataError

BUILTIN_PREFIX = "builtin:"
# builtin name -> file in this folder; each was trained on the built-in city of the generator version it stores
BUILTIN: dict[str, str] = {"hivt-64": "hivt64-city-v2.pt", "hivt-64-early": "hivt64-early-city-v2.pt"}
BUILTIN_MODEL: dict[str, str] = {"hivt-64": "hivt-64", "hivt-64-early": "hivt-64"}  # the `model` each one is
# how the shipped files were made (README.md here): train centrally, then keep what `init` needs
REPRODUCE = (
    ("fltp train-central --data synthetic:medium --epochs 28 --lr 3e-3 --batch-size 32 --val-size 150 "
     "--threads 2 --out /tmp/central-v2"),
    "python -m fltp_flower.pretrained /tmp/central-v2/best.pt fltp_flower/pretrained/hivt64-city-v2.pt",
    ("fltp train-central --data synthetic:medium --epochs 4 --lr 3e-3 --batch-size 32 --val-size 150 "
     "--threads 2 --out /tmp/central-early"),
    "python -m fltp_flower.pretrained /tmp/central-early/best.pt fltp_flower/pretrained/hivt64-early-city-v2.pt",
)


def builtin_path(name: str) -> Path:
    """The file of the shipped checkpoint `name` (a key of BUILTIN).

    Looked up beside this module, then in every `fltp_flower/pretrained` folder on `sys.path`: under `flwr run`
    this module runs from the installed app copy (FAB), which Flower restricts to source and text files, while
    the checkpoint stays in the installed package (for an editable install: the repository)."""
    if name not in BUILTIN:
        raise DataError(f"{BUILTIN_PREFIX}{name}", f"no such builtin checkpoint; builtin ones: "
                        f"{', '.join(BUILTIN_PREFIX + n for n in sorted(BUILTIN))}")
    folders = [Path(__file__).resolve().parent] + [Path(p) / "fltp_flower" / "pretrained" for p in sys.path if p]
    for folder in folders:
        if (folder / BUILTIN[name]).is_file():
            return folder / BUILTIN[name]
    raise DataError(f"{BUILTIN_PREFIX}{name}", f"{BUILTIN[name]} is not installed with fltp_flower (looked in "
                    f"{folders[0]} and each fltp_flower/pretrained folder on sys.path)")


def resolve_init(init: str) -> Path:
    """The checkpoint file an `init` value names (`builtin:<model>` or a path; `~` expanded)."""
    if init.startswith(BUILTIN_PREFIX):
        return builtin_path(init[len(BUILTIN_PREFIX):])
    return Path(init).expanduser()


def load_init(init: str, model: str) -> dict[str, torch.Tensor]:
    """The weights (a state_dict) a run of `model` starts from with `init`. DataError naming the file and the
    problem when it is missing, empty, unreadable, not a checkpoint, of another model, or its weights do not fit."""
    from fltp_flower.central import checkpoint_entries, fit_weights, read_checkpoint_file
    from fltp_flower.models.registry import model_family

    path = resolve_init(init)
    name, weights = checkpoint_entries(path, read_checkpoint_file(path), bare_model=model)
    if name != model:
        raise DataError(path, f"a {name} checkpoint, but the run's model is {model}")
    return fit_weights(path, model_family(model), weights).state_dict()


def pack(source: str | Path, target: str | Path) -> dict[str, object]:
    """Write `target`: the model name and weights of the `fltp train-central` checkpoint `source`, and the
    generator version of the built-in city it was trained on (what `init` needs; no optimiser state)."""
    from fltp_flower.central import load_checkpoint, save_atomic
    from fltp_flower.data.synthetic import GENERATOR_VERSION
    from fltp_flower.models.registry import model_family

    family, net = load_checkpoint(Path(source), model_family)
    packed: dict[str, object] = {"model_name": family.name, "model": net.state_dict(),
                                 "generator_version": GENERATOR_VERSION}
    save_atomic(packed, Path(target))
    return packed
