"""Shared matplotlib set-up (Agg backend) and an atomic PNG save."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from matplotlib.figure import Figure

from fltp_flower.data.files import atomic_path

__all__ = ["Figure", "plt", "save_figure"]


def save_figure(fig: Figure, out: str | Path, dpi: int = 120) -> Path:
    """Write `fig` as PNG atomically, then close it."""
    try:
        with atomic_path(out, suffix=".png") as tmp:
            fig.savefig(tmp, dpi=dpi, format="png")
    finally:
        plt.close(fig)
    return Path(out)
