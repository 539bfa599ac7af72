"""The shipped pretrained checkpoint (`init = "builtin:hivt-64"`): what it holds, that it was trained on the
current built-in city, and that a ServerApp running from Flower's app copy (no .pt files there) finds it."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from fltp_flower import pretrained
from fltp_flower.data.errors import DataError
from fltp_flower.data.synthetic import GENERATOR_VERSION
from fltp_flower.pretrained import BUILTIN, BUILTIN_MODEL, REPRODUCE, builtin_path, load_init

FOLDER = Path(pretrained.__file__).parent


@pytest.mark.parametrize("name", sorted(BUILTIN))
def test_shipped_checkpoint_is_of_the_current_city(name: str) -> None:
    path = builtin_path(name)
    state = torch.load(path, weights_only=False, map_location="cpu")
    assert set(state) == {"model_name", "model", "generator_version"}  # only what init needs
    assert state["model_name"] == BUILTIN_MODEL[name]
    assert path.stat().st_size < 5 * 2**20
    assert state["generator_version"] == GENERATOR_VERSION, (
        f"{path} was trained on city version {state['generator_version']}, the generator is at "
        f"{GENERATOR_VERSION}: rebuild it with the commands in {FOLDER / 'README.md'}")


def test_reproducing_commands_are_documented() -> None:
    readme = (FOLDER / "README.md").read_text()
    for command in REPRODUCE:
        assert command in readme


@pytest.mark.parametrize("name", sorted(BUILTIN))
def test_builtin_init_gives_the_shipped_weights(name: str) -> None:
    weights = load_init(f"builtin:{name}", BUILTIN_MODEL[name])
    shipped = torch.load(builtin_path(name), weights_only=False)["model"]
    assert weights.keys() == shipped.keys()
    assert all(torch.equal(weights[k], shipped[k]) for k in weights)


def test_the_early_checkpoint_is_an_earlier_stage_of_training() -> None:
    """`builtin:hivt-64-early` (what `make run` starts from) is not the finished model: their weights differ."""
    early = load_init("builtin:hivt-64-early", "hivt-64")
    full = load_init("builtin:hivt-64", "hivt-64")
    assert any(not torch.equal(early[k], full[k]) for k in full)


def test_found_through_sys_path_from_an_app_copy(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Under `flwr run` the module runs from the installed FAB, which holds no .pt: the installed package's
    folder on sys.path (here: the repository, an editable install) is used."""
    copy = tmp_path / "fab" / "fltp_flower" / "pretrained" / "__init__.py"
    copy.parent.mkdir(parents=True)
    copy.write_text((FOLDER / "__init__.py").read_text())
    monkeypatch.setattr(pretrained, "__file__", str(copy))
    monkeypatch.setattr("sys.path", [str(tmp_path / "fab"), str(FOLDER.parents[1])])
    assert builtin_path("hivt-64").resolve() == (FOLDER / BUILTIN["hivt-64"]).resolve()
    monkeypatch.setattr("sys.path", [str(tmp_path / "fab")])
    with pytest.raises(DataError, match="is not installed"):
        builtin_path("hivt-64")


def test_a_run_model_file_is_an_init_too(tmp_path: Path) -> None:
    """A run's final_model.pt (a bare state_dict) and best_model.pt (model name + weights) start a run."""
    weights = load_init("builtin:hivt-64", "hivt-64")
    torch.save(weights, tmp_path / "final_model.pt")
    torch.save({"model": weights, "model_name": "hivt-64", "round": 3}, tmp_path / "best_model.pt")
    for name in ("final_model.pt", "best_model.pt"):
        got = load_init(str(tmp_path / name), "hivt-64")
        assert all(torch.equal(got[k], weights[k]) for k in weights)
