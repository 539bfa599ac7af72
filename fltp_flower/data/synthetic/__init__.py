"""The built-in synthetic benchmark: two cities (URBAN grid, SUBURB arterials) written as Argoverse v1.1 files.

`generate_dataset(root, preset)` writes maps, train/val CSVs and `synthetic.json`; `generate_scenes(city, n)`
returns scenes in memory; `dataset_digest(root)` fingerprints a written dataset (recorded in its `synthetic.json`).
"""

from fltp_flower.data.synthetic.cities import CITIES, CITY_STYLES, city_network
from fltp_flower.data.synthetic.fingerprint import VERSION_DIGESTS, dataset_digest
from fltp_flower.data.synthetic.generate import (
    GENERATOR_VERSION,
    INFO_FILE,
    DatasetInfo,
    generate_dataset,
    generate_scenes,
    map_file_name,
    read_info,
)
from fltp_flower.data.synthetic.presets import PRESETS, Preset, get_preset

__all__ = [
    "CITIES",
    "CITY_STYLES",
    "GENERATOR_VERSION",
    "INFO_FILE",
    "PRESETS",
    "VERSION_DIGESTS",
    "DatasetInfo",
    "Preset",
    "city_network",
    "dataset_digest",
    "generate_dataset",
    "generate_scenes",
    "get_preset",
    "map_file_name",
    "read_info",
]
