"""A digest of a written synthetic dataset, and the digest each `GENERATOR_VERSION` must give.

A cached dataset is reused by its version (`generate_dataset`), so a change to what the generator writes
without a new version keeps stale data: on 2026-12-15 a fix to the generator (put-backs and parking) landed
without one, and the README's `make run` figures were measured on the stale cache. Two guards now: the pinned
digest of `tiny`, seed 0, makes such a change fail a test (`tests/data/test_synthetic.py`), and `synthetic.json`
records the digest of what was written (a cache without one predates this and is regenerated once).

The digest covers the sequence CSVs byte for byte and the map XML files with their coordinates rounded to
`MAP_DECIMALS` places: numpy's SIMD paths (AVX-512 or not) differ in the last bits of some map coordinates
(≈ 1e-13 m), which are written in full; the CSVs are written rounded. Measured with and without AVX-512 the
digests agree; a last-bit difference that falls on a rounding boundary could still split them (odds ~1e-7 a
coordinate), and another numpy version or CPU family (ARM) may simulate differently: then the digest says so.
"""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

MAP_DECIMALS = 6
DIGEST_PRESET, DIGEST_SEED = "tiny", 0
VERSION_DIGESTS: dict[str, str] = {  # GENERATOR_VERSION -> dataset_digest of tiny, seed 0 (x86-64, numpy 2.4.6)
    "2": "07b1f5344eea30d92d85988d4ad65d936b302d445d36ee57341266a137114bdf",
}
_COORDINATE = re.compile(rb'\b([xy])="([^"]+)"')


def _round_coordinates(xml: bytes) -> bytes:
    def rounded(match: re.Match[bytes]) -> bytes:
        value = round(float(match.group(2)), MAP_DECIMALS) + 0.0  # + 0.0: -0.0 and 0.0 alike
        return match.group(1) + b'="' + f"{value:.{MAP_DECIMALS}f}".encode() + b'"'

    return _COORDINATE.sub(rounded, xml)


def dataset_files(root: Path) -> list[Path]:
    """The files the digest covers: `<split>/data/*.csv` and `map_files/*.xml`, sorted by relative path."""
    files = [*root.glob("*/data/*.csv"), *root.glob("map_files/*.xml")]
    return sorted(files, key=lambda p: p.relative_to(root).as_posix())


def dataset_digest(root: str | Path) -> str:
    """sha256 (hex) over the relative path and content of every file of `dataset_files(root)`, map coordinates
    rounded to MAP_DECIMALS places."""
    root = Path(root)
    files = dataset_files(root)
    if not files:
        raise FileNotFoundError(f"{root}: no sequence CSVs or map files to digest")
    digest = hashlib.sha256()
    for path in files:
        data = path.read_bytes()
        if path.suffix == ".xml":
            data = _round_coordinates(data)
        digest.update(path.relative_to(root).as_posix().encode() + b"\0")
        digest.update(len(data).to_bytes(8, "little") + data)
    return digest.hexdigest()
