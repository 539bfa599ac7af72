"""Scenes, readers, the synthetic city, complexity scores, partitions and model features."""

from fltp_flower.data.errors import DataError
from fltp_flower.data.scene import LaneMap, Scene

__all__ = ["DataError", "LaneMap", "Scene"]
