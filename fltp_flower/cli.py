"""`fltp` — data preparation, centralized training and evaluation, visualisation.

    fltp data generate|ingest|score|partition|stats|realism   (scene data, SPEC §1, §5, §6; docs/data.md)
    fltp train-central / fltp evaluate                (the paper's Centralized and "Client 0 w/o FL" rows)
    fltp viz ...                                      (recordings, curves, tables; see docs/recording.md)
The federated run itself is `flwr run .` (README).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import typer

from fltp_flower.data.errors import DataError
from fltp_flower.data.partition import PartitionError

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="FLTP on Flower: scene data, centralized training and evaluation, visualisation. "
                  "The federated run itself is `flwr run .` (see README).")
data_app = typer.Typer(add_completion=False, no_args_is_help=True, help="Scene data: generate, ingest, score, partition, realism.")
app.add_typer(data_app, name="data")

DATA_HELP = "'synthetic:<tiny|default|large>[:<seed>]' or an Argoverse-format root (<root>/{train,val}/data/*.csv)"


def _fail(message: str) -> None:
    typer.secho(message, fg=typer.colors.RED, err=True)
    raise typer.Exit(2)


@data_app.command("generate")
def generate(out: Path = typer.Option(..., help="dataset root to write"), preset: str = "default", seed: int = 0,
             workers: int = 1) -> None:
    """Write the synthetic city as Argoverse v1.1 files (maps, train/val CSVs)."""
    from fltp_flower.data.synthetic import generate_dataset

    info = generate_dataset(out, preset, seed=seed, workers=workers, progress=True)
    typer.echo(f"wrote {info.total('train')} train + {info.total('val')} val scenes to {out}: {info.counts}")
    typer.echo(f"digest {info.digest} (city version {info.version}; compare it across machines)")


@data_app.command("ingest")
def ingest_cmd(root: Path, split: str = "train", strict: bool = False, workers: int = 1) -> None:
    """Read every CSV of a split (with the maps in <root>/map_files); report bad files."""
    from fltp_flower.data.argoverse_v1 import iter_sequence_files
    from fltp_flower.data.dataset import read_scene
    from fltp_flower.data.ingest import ingest

    map_dir = root / "map_files"
    md = str(map_dir) if map_dir.is_dir() else None
    report = ingest(iter_sequence_files(root, split), lambda p: read_scene(p, md), workers=workers, progress=True)
    typer.echo(report.summary())
    report.raise_if_strict(strict)  # a DataError: `main` prints it and exits 2


@data_app.command("score")
def score(data: str = typer.Argument(..., help=DATA_HELP)) -> None:
    """Complexity features, κ, ranks and strata of every scene (metadata parquet, built once)."""
    from fltp_flower.corpus import metadata, open_corpus

    corpus = open_corpus(data, progress=True)
    meta = metadata(corpus)
    typer.echo(f"metadata: {corpus.work / 'metadata.parquet'} ({len(meta)} scenes; bad files listed in "
               f"{corpus.work / 'ingest-report.txt'})")
    typer.echo(meta.groupby(["city", "split", "stratum"]).size().unstack(fill_value=0).to_string())


@data_app.command("partition")
def partition(data: str = typer.Argument(..., help=DATA_HELP), clients: int = 10, alpha: float = 0.5,
              seed: int = 0, val_size: int = 60, min_size: int = 2,
              mixture: str | None = typer.Option(None, help="p_H,p_M,p_E training mixture, e.g. 0.5,0.5,0"),
              mixture_size: int = typer.Option(0, help="scenes the mixture draws (0: the largest its shares allow)"),
              out: Path | None = typer.Option(None, "-o", help="manifest path (default: in the work folder)")) -> None:
    """Complexity-aware Dirichlet(alpha) partition (alpha <= 0: IID), written once as a manifest."""
    from fltp_flower.config import RunConfig
    from fltp_flower.corpus import manifest_path, metadata, open_corpus
    from fltp_flower.data.manifest import build_manifest, write_manifest
    from fltp_flower.data.partition import PartitionError

    try:  # the run config's own checks of the two keys
        settings = RunConfig(mixture=mixture or "", mixture_size=mixture_size)
        mix, size = settings.mixture_tuple(), settings.mixture_scenes()
    except ValueError as exc:
        _fail(f"--mixture / --mixture-size: {exc}")
    corpus = open_corpus(data, progress=True)
    try:
        manifest = build_manifest(metadata(corpus), clients, None if alpha <= 0 else alpha, seed, val_size,
                                  mixture=mix, min_size=min_size, source=corpus.source,  # type: ignore[arg-type]
                                  mixture_size=size)
    except PartitionError as exc:
        _fail(f"cannot partition {data}: {exc}")
    path = out or manifest_path(corpus, clients, alpha, seed, val_size, mix, size, min_size)  # type: ignore[arg-type]
    write_manifest(manifest, path)
    typer.echo(f"manifest: {path}")
    typer.echo(json.dumps({c: len(v) for c, v in manifest.clients.items()}))


@data_app.command("stats")
def stats(manifest: Path, out: Path = typer.Option(Path("partition.png"), "-o")) -> None:
    """Per-client sizes and stratum histograms of a manifest, printed and saved as a heatmap PNG."""
    from fltp_flower.corpus import metadata, open_corpus
    from fltp_flower.data.manifest import read_manifest
    from fltp_flower.data.stats import client_strata
    from viz._style import save_figure
    from viz.partition import partition_figure

    m = read_manifest(manifest)
    corpus = open_corpus(m.source.root if m.source.kind != "synthetic" else f"synthetic:{m.source.preset}:{m.source.seed}")
    meta = metadata(corpus)
    typer.echo(client_strata(m, meta).to_string())
    save_figure(partition_figure(m, meta), out)
    typer.echo(f"heatmap: {out}")


@data_app.command("realism")
def realism(source: str = typer.Argument(..., help="'synthetic:<preset>[:<seed>]', an Argoverse root "
                                         "(<root>/{train,val}/data/*.csv) or a folder of sequence CSVs"),
            against: str | None = typer.Option(None, help="real v1.1 CSVs to compare with (a folder or root; "
                                               "default: ../shared/data/argoverse/forecasting_sample/data beside "
                                               "the repo); 'none' to skip"),
            split: str = typer.Option("all", help="train, val or all (Argoverse roots only)"),
            max_scenes: int = typer.Option(600, help="at most this many scenes per city (evenly spaced)"),
            out: Path | None = typer.Option(None, help="write realism.md, realism.json and histogram PNGs here")
            ) -> None:
    """How realistic a data source is: jitter, speeds, manoeuvres, overlaps, fragments ... per city of SOURCE,
    beside real Argoverse v1.1 (definitions: docs/data.md)."""
    from fltp_flower.corpus import resolve_source
    from fltp_flower.data.realism_report import default_against, realism_report

    if split not in ("train", "val", "all"):
        _fail(f"--split must be train, val or all, got {split!r}")
    real = None if (against or "").lower() == "none" else (against or default_against())
    report = realism_report(source, real, split=split, max_scenes=max_scenes, resolve=resolve_source)
    typer.echo(report.markdown(), nl=False)
    if out is not None:
        written = report.write(out)
        typer.echo(f"wrote {', '.join(p.name for p in written)} to {out}", err=True)
    typer.echo(f"{sum(int(m['scenes']) for m in report.numbers.values())} scenes measured in "
               f"{report.seconds:.1f} s", err=True)


@app.command("train-central")
def train_central_cmd(
    data: str = typer.Option("synthetic:default", help=DATA_HELP), model: str = "hivt-64", epochs: int = 8,
    batch_size: int = 32, lr: float = 5e-4, weight_decay: float = 1e-4, dropout: float = 0.1, seed: int = 0,
    val_size: int = 60, out: Path = typer.Option(Path("central-run"), help="checkpoints and metrics.csv"),
    manifest: Path | None = None,
    client: int | None = typer.Option(None, help="train on this client's partition only ('w/o FL')"),
    resume: bool = False, threads: int = 0,
) -> None:
    """Centralized training (all train scenes, or one client's) with per-epoch validation."""
    import torch

    from fltp_flower.central import CentralConfig, train_central
    from fltp_flower.corpus import ClientChoiceError, central_data, samples, validation_samples
    from fltp_flower.models.registry import model_family

    if threads:
        torch.set_num_threads(threads)
    try:
        corpus, train_ids, val_ids, strata = central_data(data, manifest, client, val_size, seed)
    except ClientChoiceError as exc:
        _fail(str(exc))
    family = model_family(model)
    train = samples(corpus, family, train_ids, "train", progress=True)
    val, strata = validation_samples(corpus, family, val_ids, strata)
    cfg = CentralConfig(epochs, batch_size, lr, weight_decay, dropout, seed)
    metrics = train_central(family, train, val, strata, cfg, out, resume=resume)
    typer.echo(json.dumps({k: round(v, 4) for k, v in metrics.items()}, indent=1))


@app.command("evaluate")
def evaluate_cmd(checkpoint: Path, data: str = typer.Option("synthetic:default", help=DATA_HELP),
                 val_size: int = 60, seed: int = 0, manifest: Path | None = None, batch_size: int = 32) -> None:
    """Metrics of a checkpoint on the fixed mixed validation set, overall and per E/M/H stratum, beside the
    constant-velocity baseline."""
    from fltp_flower.central import load_checkpoint
    from fltp_flower.corpus import central_data
    from fltp_flower.evaluation import model_and_cv_metrics
    from fltp_flower.models.registry import model_family

    family, model = load_checkpoint(checkpoint, model_family)
    corpus, _, val_ids, strata = central_data(data, manifest, None, val_size, seed)
    metrics, cv, _, _ = model_and_cv_metrics(corpus, family, model, val_ids, strata, batch_size)
    rows = {"model": metrics, "constant-velocity": cv}
    import pandas as pd

    typer.echo(pd.DataFrame(rows).round(4).to_string())


from viz.cli import viz_app  # the visualisation commands (viz/ package, shipped with this one)

app.add_typer(viz_app, name="viz")

from fltp_flower.experiments.cli import experiment_app

app.add_typer(experiment_app, name="experiment")


def main() -> None:
    try:
        app()
    except (DataError, PartitionError) as exc:
        typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
        sys.exit(2)


if __name__ == "__main__":
    main()
