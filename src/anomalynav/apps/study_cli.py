"""``anomalynav study ...``: the paper's Table I, incremental study and inference timing."""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from anomalynav.apps.threads import Threads, use_threads
from anomalynav.atomic import check_file_apart
from anomalynav.cores import ENV_THREADS
from anomalynav.errors import InputError, Terminated
from anomalynav.models.methods import DEFAULT_PRESET

if TYPE_CHECKING:
    from anomalynav.experiments.settings import StudySettings

study_app = typer.Typer(no_args_is_help=True, pretty_exceptions_enable=False,
                        help="Reproduce the paper's study: Table I, incremental, timing.")

Backend = Annotated[str, typer.Option(help="local (process pool) or ray (Ray core tasks).")]


def _resumable(run: Callable[[Any], Path], settings: StudySettings) -> Path:
    """Run a study; Ctrl-C or SIGTERM leaves finished runs in the database and says how to
    resume."""
    try:
        return run(settings)
    except (KeyboardInterrupt, Terminated):  # exit codes stay those of an interrupt
        print(f"anomalynav: {settings.out}: finished runs are saved; rerun the same "
              "command to resume", file=sys.stderr)
        raise


@study_app.command("table")
def table(
    data_root: Annotated[Path, typer.Argument(help="Root of an ANNA-layout patch dataset.")],
    train: Annotated[list[str], typer.Option(help="Training folder (repeatable).")],
    pos: Annotated[str, typer.Option(help="Traversable test folder.")],
    neg: Annotated[str, typer.Option(help="Untraversable test folder.")],
    out: Annotated[Path, typer.Option(help="Study folder (results.sqlite inside).")],
    methods: Annotated[str, typer.Option(
        help="all (the paper's eight methods and the gauss baseline), paper (the eight) or "
             "comma-separated method names.")] = "all",
    modalities: Annotated[str, typer.Option(
        help="table1 (the paper's 13 sets in its order) or comma-separated sets.")
                          ] = "table1",
    runs: Annotated[int, typer.Option(help="Runs per cell (the paper: 10).")] = 10,
    backend: Backend = "local",
    jobs: Annotated[int, typer.Option(help="Local worker processes.")] = 1,
    address: Annotated[str | None, typer.Option(help="Ray cluster address.")] = None,
    epochs: Annotated[int | None, typer.Option(help="Main-stage epochs.")] = None,
    ae_epochs: Annotated[int | None, typer.Option(help="Autoencoder epochs.")] = None,
    train_limit: Annotated[int | None, typer.Option(
        help="Train on a seeded subsample of this many patches.")] = None,
    threads: Annotated[int | None, typer.Option(
        help="Threads per run (default: the cores this process may use minus those busy "
             f"at start-up, or ${ENV_THREADS}, divided among --jobs).")] = None,
    preset: Annotated[str, typer.Option(help="robust (default), fast or paper.")
                      ] = DEFAULT_PRESET,
    device: Annotated[str, typer.Option(help="auto, cpu or cuda.")] = "auto",
    seed: Annotated[int, typer.Option(help="Study seed.")] = 0,
    progress: Annotated[bool, typer.Option(help="Progress bar.")] = True,
) -> None:
    """Train and evaluate every cell of Table I; rerunning resumes where it stopped."""
    use_threads(None, load_torch=True)
    from anomalynav.experiments import BackendSettings, TableSettings, TrainConfig, run_table

    settings = TableSettings(
        data_root=data_root, train=tuple(train), pos=pos, neg=neg, methods=methods,
        modalities=modalities, runs=runs, out=out,
        training=TrainConfig(preset=preset, epochs=epochs, ae_epochs=ae_epochs, device=device),
        backend=BackendSettings(kind=backend, jobs=jobs, address=address, threads=threads),
        train_limit=train_limit, seed=seed, progress=progress)
    path = _resumable(run_table, settings)
    typer.echo(f"study in {path}; render it with: anomalynav study report {path}")


@study_app.command("report")
def report(
    study: Annotated[Path, typer.Argument(help="Study folder.")],
    fmt: Annotated[str, typer.Option("--format", help="md, latex or html.")] = "md",
    out: Annotated[Path | None, typer.Option(help="Write here instead of printing.")] = None,
) -> None:
    """Render Table I (mean ± std, best in bold, AUROC gradient) and TPR@5%FPR."""
    from anomalynav.experiments import render_report

    if fmt not in ("md", "latex", "html"):
        raise InputError(f"unknown format {fmt!r}; choose md, latex or html")
    if out is not None:  # a report may go beside the results, never over them
        from anomalynav.experiments.db import DB_NAME

        for name in (DB_NAME, f"{DB_NAME}-journal", f"{DB_NAME}-wal", f"{DB_NAME}-shm"):
            check_file_apart(out, study / name, "study")
    text = render_report(study, fmt, out)  # type: ignore[arg-type]
    typer.echo(f"written to {out}" if out is not None else text)


@study_app.command("incremental")
def incremental(
    data_root: Annotated[Path, typer.Argument(help="Root of the patch folders.")],
    base: Annotated[str, typer.Option(help="Base training folder.")],
    add: Annotated[list[str], typer.Option(help="Folder added in turn (repeatable).")],
    test: Annotated[list[str], typer.Option(
        help="COND=POS,NEG or COND=FOLDER (an extracted sortie with pos/ and neg/).")],
    out: Annotated[Path, typer.Option(help="Study folder.")],
    method: Annotated[str, typer.Option(help="Detection method.")] = "nvp-fixed",
    modalities: Annotated[str, typer.Option(help="Modality set.")] = "RGB+G+N",
    runs: Annotated[int, typer.Option(help="Runs per training set.")] = 1,
    backend: Backend = "local",
    jobs: Annotated[int, typer.Option(help="Local worker processes.")] = 1,
    epochs: Annotated[int | None, typer.Option(help="Main-stage epochs.")] = None,
    ae_epochs: Annotated[int | None, typer.Option(help="Autoencoder epochs.")] = None,
    train_limit: Annotated[int | None, typer.Option(help="Training subsample size.")] = None,
    seed: Annotated[int, typer.Option(help="Study seed.")] = 0,
    progress: Annotated[bool, typer.Option(help="Progress bar.")] = True,
) -> None:
    """The paper's incremental study: base, then base + each added set; ROC per condition."""
    use_threads(None, load_torch=True)
    from anomalynav.experiments import (
        BackendSettings,
        IncrementalSettings,
        TrainConfig,
        parse_test_specs,
        run_incremental,
    )

    settings = IncrementalSettings(
        data_root=data_root, base=base, add=tuple(add), test=parse_test_specs(test), out=out,
        method=method, modalities=modalities, runs=runs,
        training=TrainConfig(epochs=epochs, ae_epochs=ae_epochs),
        backend=BackendSettings(kind=backend, jobs=jobs), train_limit=train_limit, seed=seed,
        progress=progress)
    path = _resumable(run_incremental, settings)
    typer.echo(f"incremental study in {path}; anomalynav study report {path} --format html")


@study_app.command("timing")
def timing(
    methods: Annotated[str, typer.Option(help="Comma-separated methods, or all.")
                       ] = "ae,svdd-hard,nvp-fixed",
    modalities: Annotated[str, typer.Option(help="Modality set.")] = "RGB+G+N",
    device: Annotated[str, typer.Option(help="auto, cpu or cuda.")] = "auto",
    repeats: Annotated[int, typer.Option(help="Timed calls per method.")] = 20,
    threads: Threads = None,
) -> None:
    """Table III: dense inference time (ms, Hz) per method at 848x480."""
    use_threads(threads, load_torch=True)
    from anomalynav.experiments import run_timing

    names = methods if methods == "all" else [m.strip() for m in methods.split(",")]
    typer.echo(str(run_timing(methods=names, modalities=modalities, device=device,
                              repeats=repeats)))
