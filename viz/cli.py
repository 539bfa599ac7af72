"""`fltp viz ...`: figures, tables and viewers for run outputs (mounted by the main CLI as `viz`)."""

from __future__ import annotations

from pathlib import Path

import typer

viz_app = typer.Typer(
    help="Figures, tables and viewers for run outputs (RUN = run folder or its .mcap).", no_args_is_help=True
)


def _names(text: str) -> list[str]:
    """The non-empty, stripped items of a comma-separated option."""
    return [x.strip() for x in text.split(",") if x.strip()]


def _ints(text: str) -> list[int]:
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError as exc:
        raise typer.BadParameter(f"expected comma-separated integers, got {text!r}") from exc


@viz_app.command("open")
def open_cmd(
    run: Path,
    web: bool = typer.Option(None, "--web/--native", help="default: native if $DISPLAY"),
    web_port: int = 9090,
    grpc_port: int = 9876,
) -> None:
    """Open RUN's recording.rrd (or its MCAP as time series) in the Rerun viewer."""
    from viz.open import open_run

    raise typer.Exit(open_run(run, web, web_port, grpc_port))


@viz_app.command("curves")
def curves_cmd(
    runs: list[Path],
    out: Path = typer.Option(Path("curves.png"), "-o", "--out"),
    metrics: str = typer.Option("minADE,minFDE,MR,train_loss", help="comma-separated"),
) -> None:
    """minADE / minFDE / MR / train loss vs round; one line per config, mean ± std over seeds."""
    from viz._style import save_figure
    from viz.curves import curves_figure
    from viz.load import load_run

    save_figure(curves_figure([load_run(r) for r in runs], metrics.split(",")), out)
    typer.echo(f"wrote {out}")


@viz_app.command("table")
def table_cmd(
    runs: list[Path],
    rounds: str = typer.Option(..., help="e.g. 50,150,250"),
    out: Path = typer.Option(Path("table.md"), "-o", "--out"),
    metrics: str = typer.Option("minADE,minFDE,MR", help="comma-separated"),
) -> None:
    """Method × α × metric at the chosen rounds: writes OUT (Markdown) and OUT with suffix .csv."""
    from fltp_flower.data.files import atomic_write_text
    from viz.load import load_run
    from viz.tables import results_table, to_markdown

    chosen, names = _ints(rounds), metrics.split(",")
    table = results_table([load_run(r) for r in runs], chosen, names)
    text = to_markdown(table, chosen, names)
    atomic_write_text(out, text)
    atomic_write_text(out.with_suffix(".csv"), table.to_csv(index=False))
    typer.echo(text + f"wrote {out} and {out.with_suffix('.csv')}")


@viz_app.command("selection")
def selection_cmd(run: Path, out: Path = typer.Option(Path("selection.png"), "-o", "--out")) -> None:
    """Selection frequency per client against κ̄_c and its number of examples."""
    from viz._style import save_figure
    from viz.load import load_run
    from viz.selection import selection_figure

    save_figure(selection_figure(load_run(run)), out)
    typer.echo(f"wrote {out}")


@viz_app.command("screenshot")
def screenshot_cmd(
    run: Path,
    out: Path = typer.Option(Path("viewer.png"), "-o", "--out"),
    round: int = typer.Option(None, help="time cursor on the round timeline (default: the end)"),
    settle: float = typer.Option(8.0, help="seconds to let the viewer load the file"),
) -> None:
    """A 1920×1080 PNG of RUN's recording in the headless Rerun viewer (scripts/install-viewer-deps.sh)."""
    from viz.open import recording_for
    from viz.screenshot import ViewerUnavailable, screenshot

    try:
        typer.echo(f"wrote {screenshot(recording_for(run), out, round=round, settle_s=settle)}")
    except ViewerUnavailable as exc:
        typer.echo(f"cannot take a screenshot: {exc}", err=True)
        raise typer.Exit(2) from exc


@viz_app.command("record")
def record_cmd(
    weights: Path,
    out: Path = typer.Option(Path("trained-recording"), "-o", "--out", help="folder for recording.rrd"),
    model: str = typer.Option(None, help="the model of a plain state dict (final_model.pt), e.g. hivt-64"),
    data: str = typer.Option("synthetic:default", help="the data the runs validated on"),
    val_size: int = 60, seed: int = 0,
    manifest: Path = typer.Option(None, help="take the validation set from this manifest"),
    count: int = typer.Option(6, help="scenes to draw"),
    strata: str = typer.Option("E,M,H", help="draw the scenes from these strata, e.g. H"),
    label: int = typer.Option(0, help="where on the round timeline (e.g. the round the model is from)"),
    scenes: str = typer.Option("", help="these validation scenes (seq ids, comma-separated) instead of a draw"),
) -> None:
    """A recording of a trained model (checkpoint or final_model.pt) on validation scenes, with its metrics
    beside constant velocity's; open it with `fltp viz open OUT` or `fltp viz screenshot OUT`."""
    from viz.record import record_model

    path = record_model(weights, out, model=model, data=data, val_size=val_size, seed=seed, manifest=manifest,
                        count=count, strata=_names(strata), label=label, scenes=_names(scenes))
    typer.echo(f"wrote {path}")


@viz_app.command("mcap2rrd")
def mcap2rrd_cmd(run: Path, out: Path = typer.Option(Path("run.rrd"), "-o", "--out")) -> None:
    """RUN's MCAP round log as Rerun time series."""
    from viz.mcap2rrd import mcap_to_rrd

    typer.echo(f"wrote {mcap_to_rrd(run, out)}")


@viz_app.command("partition")
def partition_cmd(
    manifest: Path,
    out: Path = typer.Option(Path("partition.png"), "-o", "--out"),
    metadata: Path = typer.Option(
        None, help="corpus metadata.parquet (default: beside the manifests folder)"
    ),
) -> None:
    """Client × stratum heatmap of a partition manifest."""
    from viz._style import save_figure
    from viz.partition import load_partition, partition_figure

    save_figure(partition_figure(*load_partition(manifest, metadata)), out)
    typer.echo(f"wrote {out}")


@viz_app.command("scenes")
def scenes_cmd(
    data: str = typer.Argument(..., help="'synthetic:<preset>' or an Argoverse-format root"),
    out: Path = typer.Option(Path("scenes.png"), "-o", "--out"),
    per_cell: int = typer.Option(2, min=1, help="scenes per city × stratum cell"),
    seed: int = typer.Option(0, help="picks the scenes of each cell"),
) -> None:
    """Gallery of scenes: a row per city, columns E / M / H, map lanes, tracks and the focal agent's future."""
    from fltp_flower.data.errors import DataError
    from viz.scenes import gallery

    try:
        path = gallery(data, out, per_cell, seed)
    except DataError as exc:
        typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
        raise typer.Exit(2) from None
    typer.echo(f"wrote {path}")


if __name__ == "__main__":
    viz_app()
