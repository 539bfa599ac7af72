"""Dataset sizes of the built-in synthetic benchmark (per city; two cities)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Preset:
    """How many scenes to write per city and split, and how they are cut.

    Attributes:
        train_per_city / val_per_city: scenes per city in `<root>/train` and `<root>/val`.
        scenes_per_chunk: scenes cut from one independent simulation run (the unit of parallel work).
    """

    name: str
    train_per_city: int
    val_per_city: int
    scenes_per_chunk: int = 300


PRESETS: dict[str, Preset] = {
    "tiny": Preset("tiny", train_per_city=40, val_per_city=20, scenes_per_chunk=40),
    "default": Preset("default", train_per_city=200, val_per_city=60, scenes_per_chunk=200),  # `flwr run .`
    "medium": Preset("medium", train_per_city=600, val_per_city=150, scenes_per_chunk=300),
    "scale": Preset("scale", train_per_city=1_500, val_per_city=60, scenes_per_chunk=300),  # C = 1,000 clients
    "large": Preset("large", train_per_city=10_000, val_per_city=2_000, scenes_per_chunk=500),
}


def get_preset(name: str) -> Preset:
    """The preset called `name`; ValueError naming the choices otherwise."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown synthetic preset {name!r}; choose from {sorted(PRESETS)}") from None
