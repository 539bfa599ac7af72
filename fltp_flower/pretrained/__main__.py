"""`python -m fltp_flower.pretrained SOURCE TARGET`: pack a `fltp train-central` checkpoint for `init`."""

from __future__ import annotations

import sys

from fltp_flower.pretrained import pack

if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit("usage: python -m fltp_flower.pretrained SOURCE.pt TARGET.pt")
    packed = pack(sys.argv[1], sys.argv[2])
    print(f"wrote {sys.argv[2]}: {packed['model_name']}, city generator version {packed['generator_version']}")
