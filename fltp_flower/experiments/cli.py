"""`fltp experiment list | run STUDY | report STUDY | power STUDY | verdicts` (--size, --seeds 1,2,3, --root DIR; run: --cells)."""

from __future__ import annotations

import signal
import sys
from pathlib import Path

import typer

from fltp_flower.config import runs_home
from fltp_flower.experiments.jobs import REPO

experiment_app = typer.Typer(help="The paper's studies: grids of `flwr run` configs, seeds, paired statistics.",
                             no_args_is_help=True)
DEFAULT_ROOT = REPO / "experiments"
SEEDS_OPTION = typer.Option(None, help="e.g. 0,1,2")
ROOT_HELP = "where the round logs live (<root>/<study>/<size>/<cell>/seed<k>-<key>.mcap)"
ROOT_OPTION = typer.Option(DEFAULT_ROOT, help=ROOT_HELP)


def _seeds(text: str | None) -> list[int] | None:
    if not text:
        return None
    try:
        return [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise typer.BadParameter(f"--seeds takes comma-separated integers, got {text!r}") from None


def _names(text: str | None) -> list[str] | None:
    names = [n.strip() for n in (text or "").split(",") if n.strip()]
    return names or None


def _study(name: str, size: str):
    from fltp_flower.experiments.studies import get_study

    try:
        study = get_study(name)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from None
    if size not in study.sizes:
        raise typer.BadParameter(f"study {name!r} has sizes {list(study.sizes)}, not {size!r}")
    return study


@experiment_app.command("list")
def list_cmd(size: str = "small") -> None:
    """The studies, their cells at `size`, and how many runs each needs."""
    from fltp_flower.experiments.studies import STUDIES

    for study in STUDIES.values():
        if size not in study.sizes:
            continue
        cells = study.cells(size)
        seeds = study.seeds.get(size, (0,))
        typer.echo(f"{study.name}: {len(cells)} cells x {len(seeds)} seeds - {study.description}")
        for cell in cells:
            what = f"train-central, {cell.length} epochs" if cell.central else f"R={cell.length}"
            typer.echo(f"    {cell.name}  (C={cell.clients}, {what})")


def _exit_on_sigterm(*_: object) -> None:
    """The first SIGTERM ends the study (SystemExit, so its clean-up runs); later ones are ignored, so that a second
    `kill` cannot cut that clean-up short and leave processes behind."""
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    sys.exit(143)


@experiment_app.command("run")
def run_cmd(study: str, size: str = "small", seeds: str | None = SEEDS_OPTION,
            root: Path = ROOT_OPTION, report: bool = True,
            keep_models: Path | None = typer.Option(None, help="keep each run's final global model (final_model.pt) "
                                                    "under this folder, as <study>/<size>/<cell>/seed<k>-<key>.pt "
                                                    "(outside the repository: weights are not committed)"),
            work: Path | None = typer.Option(None, help="where runs in progress keep their folders (checkpoints), so a "
                                      "stopped study goes on from the last completed round; default "
                                      "$FLTP_RUNS_HOME/experiments (~/fltp-runs/experiments)"),
            parallel: int = typer.Option(1, min=1, help="runs at once, each with a Flower SuperLink of its own (same "
                                         "results; worth it where one run leaves cores idle)"),
            cells: str | None = typer.Option(None, help="only these cells, comma-separated, as `fltp experiment list` "
                                             "names them (the report still covers the whole study)")) -> None:
    """Run the study's missing cells x seeds (finished ones, by config hash, are skipped), then its report."""
    from fltp_flower.experiments.jobs import jobs
    from fltp_flower.experiments.results import write_report
    from fltp_flower.experiments.runner import run_study

    s, chosen, only = _study(study, size), _seeds(seeds), _names(cells)
    try:
        jobs(s, size, chosen, root, only)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--cells") from None
    # `kill PID` (SIGTERM) ends the study like Ctrl-C: its SuperLink stopped, the run in progress kept in `work`
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
    try:
        run_study(s, size, chosen, root, echo=lambda m: typer.echo(m), keep_models=keep_models,
                  work=work or runs_home() / "experiments", parallel=parallel, cells=only)
    except RuntimeError as exc:
        typer.echo(f"[experiment] stopped: {exc}", err=True)
        raise typer.Exit(1) from None
    if report:
        typer.echo(f"[experiment] report: {write_report(s, size, _seeds(seeds), root)}")


@experiment_app.command("power")
def power_cmd(study: str, size: str = "fleet", seeds: str | None = SEEDS_OPTION, root: Path = ROOT_OPTION) -> None:
    """docs/preregistration.md §4 from finished (pilot) runs: the registered differences per seed, sigma and the
    number of seeds it asks for."""
    from fltp_flower.experiments import registered as reg
    from fltp_flower.experiments.results import final_results, registered_diffs

    s = _study(study, size)
    if not s.registered:
        raise typer.BadParameter(f"study {study!r} has no registered comparisons", param_hint="STUDY")
    diffs = registered_diffs(s, final_results(s, size, _seeds(seeds), root))
    for name, d in diffs.items():
        typer.echo(f"{name}: {reg.OUTCOME} differences {[round(x, 3) for x in d]}")
    sigma, n = reg.seeds_needed(diffs)
    typer.echo(f"sigma = {sigma:.3f} m (pooled, floor {reg.SD_FLOOR_M} m); seeds for power 0.8 at "
               f"{reg.EFFECT_M} m, level 0.05/{len(diffs)}: {n}")


@experiment_app.command("report")
def report_cmd(study: str, size: str = "small", seeds: str | None = SEEDS_OPTION,
               root: Path = ROOT_OPTION) -> None:
    """results.csv, results.md and figures, rebuilt from the committed round logs (no training)."""
    from fltp_flower.experiments.results import write_report

    try:
        typer.echo(str(write_report(_study(study, size), size, _seeds(seeds), root)))
    except FileNotFoundError as exc:
        typer.echo(str(exc), err=True)
        raise typer.Exit(2) from None


@experiment_app.command("verdicts")
def verdicts_cmd(size: str = "fleet", root: Path = ROOT_OPTION,
                 write: Path | None = typer.Option(None, help="rebuild the verdict block of this markdown file "
                                                   "(docs/results.md) instead of printing it")) -> None:
    """The verdict table (claim | paper | small | registered size | verdict) from the committed round logs:
    study `decisive`'s registered comparisons, `selection` at small beside them (docs/preregistration.md)."""
    from fltp_flower.experiments.verdicts import markdown, verdict_table, write_verdicts

    try:
        if write is None:
            typer.echo(markdown(verdict_table(root, size), f"fltp experiment verdicts --size {size}"))
        else:
            write_verdicts(root, write, size)
            typer.echo(str(write))
    except (ValueError, FileNotFoundError) as exc:
        typer.echo(str(exc), err=True)
        raise typer.Exit(2) from None
