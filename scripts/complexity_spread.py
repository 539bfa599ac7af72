"""Complexity inside each city: strata counts, mean features, and the spread of client mean κ̄_c per city
against the gap between the cities, for Dirichlet partitions at α = 1 and 0.1 (docs/data.md).

    python scripts/complexity_spread.py synthetic:medium [--clients 10] [--seed 0]
"""

from __future__ import annotations

import argparse

import numpy as np

from fltp_flower.corpus import metadata, open_corpus
from fltp_flower.data.manifest import build_manifest


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data")
    parser.add_argument("--clients", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--val-size", type=int, default=150)
    args = parser.parse_args()
    corpus = open_corpus(args.data)
    meta = metadata(corpus)
    train = meta[meta.split == "train"]
    print(train.groupby("city")[["t", "v", "d", "lambda", "kappa"]].mean().round(2))
    print(train.groupby(["city", "stratum"]).size().unstack())
    by_id = train.set_index("seq_id")
    for alpha in (1.0, 0.1):
        m = build_manifest(meta, args.clients, alpha, args.seed, args.val_size, source=corpus.source)
        means: dict[str, list[float]] = {}
        for cid, ids in sorted(m.clients.items()):
            means.setdefault(m.client_city[cid], []).append(float(by_id.loc[list(ids), "kappa"].mean()))
        for city, values in sorted(means.items()):
            print(f"alpha {alpha:g} {city}: client mean kappa {np.round(values, 2).tolist()}, "
                  f"range {max(values) - min(values):.2f}")
        cities = sorted(means)
        gap = abs(np.mean(means[cities[0]]) - np.mean(means[cities[-1]]))
        print(f"alpha {alpha:g}: gap between the cities' mean client kappa {gap:.2f}")


if __name__ == "__main__":
    main()
