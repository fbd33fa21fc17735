"""The ``anomalynav`` command line: one command per pipeline stage, mirroring the Python API.

Bad input ends with one line on stderr naming the file and the problem, and exit code 2.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from anomalynav.apps.study_cli import study_app
from anomalynav.apps.threads import Threads, release_threads, use_threads
from anomalynav.atomic import check_apart, check_file_apart, public_path, resolved
from anomalynav.errors import InputError, Terminated, naming, os_error_line
from anomalynav.models.methods import (
    DEFAULT_METHOD,
    DEFAULT_PRESET,
    METHODS,
    PRESET_NAMES,
    check_negatives,
    method_spec,
    parse_device,
)

if TYPE_CHECKING:
    import numpy as np

    from anomalynav.models.inputs import ScoringModel
    from anomalynav.pipeline.planning import CostModel

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    help="Learn safe terrain from a legged robot's footsteps; flag everything else as anomalous.",
)

app.add_typer(study_app, name="study")


#: Options several commands share, written once.
Progress = Annotated[bool, typer.Option(help="Show progress bars.")]
ScoringDevice = Annotated[str | None, typer.Option(
    help="Device to score on: auto, cpu, cuda, cuda:N or mps (default: the model's).")]


def _choice(value: str, allowed: tuple[str, ...], what: str) -> str:
    """Validate an option against its allowed values with a one-line error."""
    if value not in allowed:
        raise InputError(f"unknown {what} {value!r}; choose from {', '.join(allowed)}")
    return value


#: Settings fields of ``navigate`` and ``online`` -> their options, for the messages.
NAVIGATE_FLAGS = {"world_seed": "--world-seed", "seed": "--seed",
                  "frame_interval_s": "--frame-interval", "footprint_m": "--footprint",
                  "unknown_cost": "--unknown-cost", "decisive_range_m": "--decisive-range",
                  "time_limit_s": "--time-limit"}
#: Fusion settings of ``map`` -> its options.
MAP_FLAGS = {"target_rate": "--target-rate", "traversable_logit": "--traversable-logit",
             "border_px": "--border-px", "full_confidence_m": "--full-confidence-m",
             "full_confidence_cos": "--full-confidence-cos", "max_step_m": "--max-step",
             "decisive_range_m": "--decisive-range"}
#: navigate's start and goal are checked on the world, once it is built.
ENDS_FLAGS = {"start_xy": "--start", "goal_xy": "--goal"}
ONLINE_FLAGS = {"buffer_frames": "--buffer-frames", "recent_rows": "--recent-rows",
                "replay_rows": "--replay-rows", "prior_weight": "--prior-weight",
                "min_rows": "--min-rows", "seed": "--seed"}


def _load_detector(run_dir: Path, device: str | None) -> ScoringModel:
    """The run's Detector on ``--device`` (default: the device it records), or an exported
    .onnx file on ONNX Runtime (``deploy.runtime.load_model``)."""
    from anomalynav.deploy.runtime import load_model

    return load_model(run_dir, device=None if device is None else parse_device(device))


def _is_torch_run(path: Path) -> bool:
    """Whether ``path`` names a run folder (scored with torch), not an exported .onnx."""
    from anomalynav.deploy.runtime import ONNX_SUFFIX

    return path.suffix != ONNX_SUFFIX


def _model_path(path: Path) -> Path:
    """A run folder written by 'train' or an .onnx file written by 'export-model'."""
    from anomalynav.deploy.runtime import ONNX_SUFFIX, check_onnx_file

    if path.suffix == ONNX_SUFFIX:
        return check_onnx_file(path)
    return _existing_dir(path, "run")


def _existing_dir(path: Path, what: str) -> Path:
    if not path.is_dir():
        raise InputError(f"{what} folder does not exist" if not path.exists()
                         else f"{what} is not a folder", path)
    return path


@app.command()
def train(
    data_root: Annotated[Path, typer.Argument(help="Root of an ANNA-layout patch dataset.")],
    out: Annotated[Path, typer.Option("--out", help="Run folder to write (model + logs).")],
    train_folders: Annotated[list[str], typer.Option(
        "--train", help="Training folder under DATA_ROOT (repeatable; searched recursively).")],
    modalities: Annotated[str, typer.Option(help="Modality set, e.g. RGB+G+N, D, RGB+D+A.")
                          ] = "RGB+G+N",
    method: Annotated[str, typer.Option(
        help="One of: " + ", ".join(METHODS) + f" (default {DEFAULT_METHOD}: chosen on the "
             "hard validation set, docs/quality.md; nvp-fixed is the paper's best).")
                      ] = DEFAULT_METHOD,
    preset: Annotated[str, typer.Option(
        help="robust (default): RGB re-exposed at random, 8 epochs (chosen on the hard "
             "validation set, docs/quality.md); fast: the earlier 30+30/100-epoch default; "
             "paper: the paper's 350+150 epochs, lr 1e-4.")] = DEFAULT_PRESET,
    epochs: Annotated[int | None, typer.Option(help="Main-stage epochs (overrides preset).")
                      ] = None,
    ae_epochs: Annotated[int | None, typer.Option(
        help="Autoencoder (pre)training epochs (overrides preset).")] = None,
    batch_size: Annotated[int | None, typer.Option(help="Batch size (overrides preset).")
                          ] = None,
    lr: Annotated[float | None, typer.Option(help="Learning rate (overrides preset).")] = None,
    seed: Annotated[int, typer.Option(help="Random seed; same seed, same numbers.")] = 0,
    device: Annotated[str, typer.Option(
        help="auto (CUDA if present), cpu, cuda, cuda:N or mps.")] = "auto",
    monitor_pos: Annotated[str | None, typer.Option(
        help="Folder of traversable patches whose AUROC is logged (monitoring only).")] = None,
    monitor_neg: Annotated[str | None, typer.Option(
        help="Folder of untraversable patches for the monitored AUROC.")] = None,
    negatives: Annotated[str | None, typer.Option(
        help="Folder under DATA_ROOT of a few (10-100) labelled untraversable patches to "
             "train on (ae and svdd methods: Deep SAD's term pushes their scores up).")
                         ] = None,
    threads: Threads = None,
    progress: Progress = True,
) -> None:
    """Train a detector on traversable patches; writes model.safetensors, model.json, logs/."""
    use_threads(threads, load_torch=True)
    from anomalynav.data.modalities import ModalitySet

    method_spec(method)
    _choice(preset, PRESET_NAMES, "preset")
    parse_device(device)
    ms = ModalitySet.parse(modalities)
    from anomalynav.atomic import atomic_dir, check_apart, check_replaceable
    from anomalynav.data.anna import load_anna
    from anomalynav.models.detector import FORMAT, MODEL_JSON, Detector

    _existing_dir(data_root, "data root")
    if (monitor_pos is None) != (monitor_neg is None):
        raise InputError("--monitor-pos and --monitor-neg go together")
    if negatives is not None:
        check_negatives(method_spec(method))
        _check_negatives_apart(data_root, negatives, train_folders)
    inputs = [f for f in (*train_folders, monitor_pos, monitor_neg, negatives)
              if f is not None]
    check_apart(out, data_root, "data root", inside_ok=True)
    for folder in inputs:
        check_apart(out, data_root / folder, "training or monitor folder")
    check_replaceable(out, MODEL_JSON, FORMAT, "a run folder written by 'train'")
    t0 = time.perf_counter()
    train_set = load_anna(data_root, train_folders, modalities=ms, progress=progress)
    monitor = None
    if monitor_pos is not None and monitor_neg is not None:
        monitor = (load_anna(data_root, [monitor_pos], modalities=ms, progress=progress),
                   load_anna(data_root, [monitor_neg], modalities=ms, progress=progress))
    negative_set = None if negatives is None else load_anna(
        data_root, [negatives], modalities=ms, progress=progress)
    det = Detector(method=method, modalities=str(ms), preset=preset, epochs=epochs,
                   ae_epochs=ae_epochs, batch_size=batch_size, lr=lr, seed=seed, device=device)
    with naming(data_root), atomic_dir(out) as tmp:
        det.fit(train_set, monitor=monitor, log_dir=tmp / "logs", progress=progress,
                negatives=negative_set)
        det.save(tmp)
    with_negs = "" if negative_set is None else f" and {len(negative_set)} negatives"
    typer.echo(f"trained {method} on {ms} ({len(train_set)} patches{with_negs}) in "
               f"{time.perf_counter() - t0:.1f} s; threshold {det.threshold_:.4g}; "
               f"model in {out}")


def _check_negatives_apart(data_root: Path, negatives: str, train_folders: list[str]) -> None:
    """Refuse labelled negatives that are, hold or lie in a training folder: the same
    patches cannot be hazards and traversable examples at once."""
    negs = resolved(data_root / negatives)
    for folder in train_folders:
        tr = resolved(data_root / folder)
        if negs == tr or negs in tr.parents or tr in negs.parents:
            raise InputError(f"--negatives {negatives!r} overlaps the training folder "
                             f"{folder!r}: labelled hazards cannot be traversable examples "
                             "too", data_root)


def _negative_classes(neg_dir: Path, n: int) -> np.ndarray | None:
    """The hazard class of each negative when ``neg_dir`` is the ``neg/`` folder of an
    extract output whose ``patches.csv`` records them for exactly its ``n`` samples, else
    None (an ANNA folder, a sortie without hazard images, a csv that does not match)."""
    from anomalynav.pipeline.extract import read_sample_hazards

    if neg_dir.resolve().name != "neg" or not (neg_dir.parent / "patches.csv").is_file():
        return None
    try:
        classes = read_sample_hazards(neg_dir.parent)
    except InputError:
        return None
    return classes if len(classes) == n and (classes >= 0).all() else None


@app.command()
def evaluate(
    run_dir: Annotated[Path, typer.Argument(
        help="Run folder written by 'train', or a model.onnx written by 'export-model'.")],
    data_root: Annotated[Path, typer.Argument(help="Root of an ANNA-layout patch dataset.")],
    pos: Annotated[str, typer.Option(help="Folder of traversable (positive) test patches.")],
    neg: Annotated[str, typer.Option(help="Folder of untraversable (negative) test patches.")],
    json_path: Annotated[Path | None, typer.Option(
        "--json", help="Write the metrics here (the ROC plot goes next to it).")] = None,
    roc: Annotated[Path | None, typer.Option(help="Write the ROC plot (PNG) here.")] = None,
    device: ScoringDevice = None,
    threads: Threads = None,
    progress: Progress = True,
) -> None:
    """Score test patches; print AUROC and TPR@5%FPR (traversable = positive class)."""
    use_threads(threads, load_torch=_is_torch_run(run_dir))
    from anomalynav.atomic import atomic_file
    from anomalynav.data.anna import load_anna
    from anomalynav.data.sortie import HAZARD_NAMES
    from anomalynav.metrics import (
        evaluate_by_class,
        evaluate_by_depth,
        evaluate_scores,
        group_lines,
        threshold_line,
    )
    from anomalynav.viz.figures import EVALUATE_ROC, roc_figure

    _model_path(run_dir)
    _existing_dir(data_root, "data root")
    det = _load_detector(run_dir, device)
    for path in (json_path, roc):
        if path is not None and path.is_dir():
            raise InputError("is a folder; give the name of the file to write", path)
    if roc is None and json_path is not None:
        roc = json_path.with_name(json_path.stem + "_roc.png")
    for path in (json_path, roc):
        if path is not None:
            check_file_apart(path, run_dir, "model")
            check_file_apart(path, data_root, "data root")
    pos_set = load_anna(data_root, [pos], modalities=det.modalities, progress=progress)
    neg_set = load_anna(data_root, [neg], modalities=det.modalities, progress=progress)
    s_pos, s_neg = det.score(pos_set), det.score(neg_set)
    thr = float(det.threshold_)
    result = {**evaluate_scores(s_pos, s_neg, thr), "method": det.method,
              "modalities": str(det.modalities), "pos": pos, "neg": neg,
              "run": str(run_dir),
              "by_depth": evaluate_by_depth(s_pos, s_neg, pos_set.centre_depth,
                                            neg_set.centre_depth, thr)}
    typer.echo(f"{det.method} {det.modalities}: AUROC {result['auroc']:.4f}  "
               f"TPR@5%FPR {result['tpr_at_5fpr']:.4f}  "
               f"(n_pos {result['n_pos']}, n_neg {result['n_neg']})")
    typer.echo(threshold_line(result))
    typer.echo(group_lines("by centre depth:", result["by_depth"]))
    classes = _negative_classes(data_root / neg, len(s_neg))
    if classes is not None:
        result["by_class"] = evaluate_by_class(s_pos, s_neg, classes, HAZARD_NAMES, thr)
        typer.echo(group_lines("by hazard class of the negatives (each against all "
                               "positives):", result["by_class"]))
    if roc is not None:
        png = roc_figure({f"{det.method} {det.modalities}": (s_pos, s_neg)},
                         f"ROC on {pos} vs {neg}", EVALUATE_ROC)
        with atomic_file(roc) as tmp:
            tmp.write_bytes(png)
        result["roc_png"] = str(roc)
        typer.echo(f"ROC plot: {roc}")
    if json_path is not None:
        with atomic_file(json_path) as tmp:
            tmp.write_text(json.dumps(result, indent=2) + "\n")
        typer.echo(f"metrics: {json_path}")


@app.command("export-model")
def export_model(
    run_dir: Annotated[Path, typer.Argument(help="Run folder written by 'train'.")],
    to: Annotated[Path, typer.Option("--to", help="ONNX file to write, e.g. model.onnx.")],
    cell_step: Annotated[int, typer.Option(
        "--cell-step",
        help="Score every N-th cell of a frame along each axis and interpolate the rest "
             "(as navigate scores with torch: 2; about N^2 fewer operations after the "
             "encoder's first layers). 1: every cell, exact. Patches are exact either "
             "way.")] = 1,
) -> None:
    """Export a trained run as one ONNX graph (frames and patches -> cell scores), its
    threshold and pre-processing in the metadata: score with ONNX Runtime, without torch."""
    from anomalynav.deploy.runtime import ONNX_SUFFIX

    _existing_dir(run_dir, "run")
    if to.suffix != ONNX_SUFFIX:
        raise InputError("the ONNX file's name must end in .onnx" if to.name != ONNX_SUFFIX
                         else "the ONNX file needs a name before .onnx", to)
    if to.is_dir():
        raise InputError("is a folder; give the name of the file to write", to)
    from anomalynav.deploy.export import export_onnx
    from anomalynav.models.inputs import checked_cell_step

    checked_cell_step(cell_step, "--cell-step")

    det = _load_detector(run_dir, "cpu")
    export_onnx(det, to, cell_step)
    typer.echo(f"{det.method} {det.modalities} exported to {to} "
               f"({to.stat().st_size / 1e6:.1f} MB); score with: anomalynav infer {to} SORTIE")


def _resolution(text: str | None) -> tuple[int, int] | None:
    if text is None:
        return None
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise InputError(f"resolution {text!r} is not WIDTHxHEIGHT, e.g. 848x480") from None
    if w < 32 or h < 32:
        raise InputError(f"resolution {text!r} is too small (at least 32x32)")
    return w, h


@app.command()
def simulate(
    out: Annotated[Path, typer.Option("--out", help="Sortie folder to write.")],
    world: Annotated[str, typer.Option(
        help="base (park/forest/farm), site (rescue ground) or valsite (the validation set's "
             "ground: materials and hazards no other world has).")] = "site",
    condition: Annotated[str, typer.Option(
        help="sun, twilight, rain, wet or fire; or a comma-separated schedule "
             "(sun,twilight,rain): the condition changes mid-walk, equal spans of time.")
    ] = "sun",
    frames: Annotated[int, typer.Option(help="Number of frames.")] = 100,
    seed: Annotated[int, typer.Option(help="Random seed; same seed, same files.")] = 0,
    resolution: Annotated[str | None, typer.Option(
        help="WIDTHxHEIGHT (default: 640x480 base, 848x480 site).")] = None,
    pitch: Annotated[float | None, typer.Option(
        help="Camera downward pitch in degrees (default varies with the seed).")] = None,
    progress: Progress = True,
) -> None:
    """Simulate a sortie: RGB-D frames, poses, footholds and ground truth of a legged robot."""
    if frames < 1:
        raise InputError(f"--frames must be at least 1, got {frames}")
    size = _resolution(resolution)
    from anomalynav.sim import SimSettings, simulate_sortie

    with naming(out):
        settings = SimSettings(world=world, condition=condition, frames=frames, seed=seed,
                               resolution=size, pitch_deg=pitch)
        path = simulate_sortie(out, settings, progress=progress)
    typer.echo(f"sortie written to {path}")


@app.command()
def show(
    sortie: Annotated[Path, typer.Argument(help="Sortie folder.")],
    out: Annotated[Path, typer.Option("--out", help="Contact sheet PNG to write.")],
    frames: Annotated[int, typer.Option(help="Number of frames on the sheet.")] = 6,
) -> None:
    """Draw a contact sheet of a sortie (RGB, depth, labels, footholds) as a PNG."""
    from anomalynav.sim import contact_sheet

    _existing_dir(sortie, "sortie")
    check_file_apart(out, sortie, "sortie")
    typer.echo(f"contact sheet: {contact_sheet(sortie, out, n_frames=frames)}")


@app.command()
def extract(
    sortie: Annotated[Path, typer.Argument(help="Sortie folder (simulated or ingested).")],
    out: Annotated[Path, typer.Option("--out", help="Patch folder to write (ANNA layout).")],
    negatives: Annotated[str | None, typer.Option(
        help="'gt' (from the sortie's ground truth) or a labels JSON of (frame, u, v, label)."
    )] = None,
    limit: Annotated[int | None, typer.Option(
        help="At most this many positives and this many negatives (balanced).")] = None,
    horizon: Annotated[float, typer.Option(
        help="Metres of travel before a touchdown within which frames may view the foothold."
    )] = 3.0,
    max_views: Annotated[int, typer.Option(help="At most this many patches per foothold.")
                         ] = 3,
    window: Annotated[int, typer.Option(help="FALS normal window in pixels (odd).")] = 15,
    seed: Annotated[int, typer.Option(help="Random seed for the subsampling.")] = 0,
    depth_bands: Annotated[int, typer.Option(
        help="With --negatives gt: draw negatives at the positives' centre depths, in this "
             "many bands at quantiles of the footholds' depths, as many of each class per "
             "band; 0: negatives at any depth (the AUROC then measures distance too).")] = 8,
    progress: Progress = True,
) -> None:
    """Cut foothold patches (positives) and, for test sorties, negatives into ANNA folders."""
    _existing_dir(sortie, "sortie")
    if limit is not None and limit < 1:
        raise InputError(f"--limit must be at least 1, got {limit}")
    from anomalynav.pipeline.extract import ExtractSettings, extract_sortie

    settings = ExtractSettings(negatives=negatives, limit=limit, horizon_m=horizon,
                               window=window, seed=seed, max_views=max_views,
                               depth_bands=depth_bands)
    summary = extract_sortie(sortie, out, settings, progress=progress)
    labels = summary["label_file"]
    dropped = f"; {labels['duplicates_dropped']} duplicate label entries dropped" if labels else ""
    typer.echo(f"patches written to {out}: {json.dumps(summary['counts'])}{dropped}")
    depth = summary["centre_depth_m"]
    if depth["neg"].get("n"):
        typer.echo(f"median centre depth: positives {depth['pos']['median']:.2f} m, negatives "
                   f"{depth['neg']['median']:.2f} m"
                   + (" (depth-matched)" if depth["matched"] else ""))
    for warning in summary["warnings"]:
        typer.secho(f"WARNING: {warning}", err=True, fg="yellow")


@app.command()
def ingest(
    bag: Annotated[Path, typer.Argument(help="ROS1 .bag, ROS2 bag folder or .mcap file.")],
    config: Annotated[Path, typer.Option(help="topics.yaml naming topics and frames "
                                              "(see examples/).")],
    out: Annotated[Path, typer.Option("--out", help="Sortie folder to write.")],
    every: Annotated[int, typer.Option(help="Keep every N-th paired frame.")] = 1,
    max_frames: Annotated[int | None, typer.Option(help="Stop after this many frames.")
                          ] = None,
    progress: Progress = True,
) -> None:
    """Turn a robot's bag into a sortie: paired colour+depth, poses from TF, footholds."""
    if every < 1:
        raise InputError(f"--every must be at least 1, got {every}")
    from anomalynav.ros.ingest import ingest_bag

    summary = ingest_bag(bag, config, out, every=every, max_frames=max_frames,
                         progress=progress)
    typer.echo(f"sortie written to {out}: {summary['frames']} frames, "
               f"{summary['footholds']} footholds; unpaired colour "
               f"{summary['unpaired_colour']}, depth {summary['unpaired_depth']}; "
               f"skipped at TF gaps {summary['tf_gap_skipped']}")


def _xy(text: str, what: str) -> tuple[float, float]:
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise InputError(f"{what} {text!r} is not X,Y in metres, e.g. 1.5,-2") from None
    return x, y


@app.command()
def infer(
    run_dir: Annotated[Path, typer.Argument(
        help="Run folder written by 'train', or a model.onnx written by 'export-model'.")],
    sortie: Annotated[Path, typer.Argument(help="Sortie folder.")],
    out: Annotated[Path, typer.Option("--out", help="Output folder (scores, overlays).")],
    threshold: Annotated[float | None, typer.Option(
        help="Anomaly threshold (default: the model's, from held-out positives).")] = None,
    every: Annotated[int, typer.Option(help="Score every N-th frame.")] = 1,
    cell_step: Annotated[int, typer.Option(
        "--cell-step",
        help="Score every N-th cell of a frame along each axis and interpolate the rest "
             "(about N^2 fewer operations after the encoder's first layers; navigate "
             "uses 2). 1: every cell, exact. An ONNX model scores as it was exported "
             "(export-model --cell-step).")] = 1,
    evaluate: Annotated[bool, typer.Option(
        help="Also compute per-pixel AUROC against the sortie's ground-truth labels.")
                        ] = False,
    device: ScoringDevice = None,
    threads: Threads = None,
    progress: Progress = True,
) -> None:
    """Dense anomaly maps for every frame: float scores (.npy) and Fig. 4-style overlays."""
    use_threads(threads, load_torch=_is_torch_run(run_dir))
    _model_path(run_dir)
    _existing_dir(sortie, "sortie")
    check_apart(out, run_dir, "model", inside_ok=True)
    from anomalynav.data.sortie import read_sortie
    from anomalynav.models.inputs import checked_cell_step
    from anomalynav.pipeline.infer import check_labelled, infer_sortie

    checked_cell_step(cell_step, "--cell-step")
    det = _load_detector(run_dir, device)
    with naming(sortie):  # --threshold, --every: about what they make of this sortie
        frames = read_sortie(sortie)
        if evaluate:
            check_labelled(frames, every)
        summary = infer_sortie(det, frames, out, threshold=threshold, every=every,
                               cell_step=cell_step, progress=progress)
        typer.echo(f"score maps and overlays in {out}")
        if evaluate:  # from the score maps just computed, not scored again
            if summary["pixel_metrics"] is None:
                raise InputError("the sortie has no ground-truth label images")
            from anomalynav.metrics import group_lines, threshold_line

            metrics = summary["pixel_metrics"]
            if metrics["overall"] is not None:
                typer.echo(f"pixel AUROC {metrics['overall']['auroc']:.4f}; "
                           + threshold_line(metrics["overall"]))
            typer.echo(group_lines("by centre depth:", metrics["by_depth"]))
            typer.echo(json.dumps(metrics, indent=1))


@app.command()
def online(
    sortie: Annotated[Path, typer.Argument(help="Sortie folder, replayed frame by frame.")],
    out: Annotated[Path, typer.Option("--out", help="Output folder: an infer folder (score "
                                      "maps, overlays) plus updates.jsonl and model/.")],
    model: Annotated[Path | None, typer.Option(
        help="A gauss run folder written by 'train' to start from (its Gaussian counts as "
             "--prior-weight footholds' rows).")] = None,
    from_scratch: Annotated[bool, typer.Option(
        "--from-scratch", help="Start with no model: frames score as unknown until "
                               "--min-rows rows of footholds were seen.")] = False,
    modalities: Annotated[str | None, typer.Option(
        help="From scratch: the channel stack (default RGB+G+N; a run brings its own).")
    ] = None,
    buffer_frames: Annotated[int, typer.Option(
        help="Recent frames a new touchdown can be seen in.")] = 16,
    recent_rows: Annotated[int, typer.Option(help="Newest positive rows fitted on.")] = 600,
    replay_rows: Annotated[int, typer.Option(
        help="Reservoir of older rows kept (replay: old ground is not forgotten).")] = 600,
    prior_weight: Annotated[float, typer.Option(
        help="How many rows the starting model counts as.")] = 200.0,
    min_rows: Annotated[int, typer.Option(
        help="From scratch: rows before the first model.")] = 20,
    seed: Annotated[int, typer.Option(help="Seed of the view cap and the reservoir.")] = 0,
    overlays: Annotated[bool, typer.Option(help="Write overlay PNGs.")] = True,
    threads: Threads = None,
    progress: Progress = True,
) -> None:
    """Learn while walking: score each frame with the current model, adapt it from the
    footholds that follow (no labels used)."""
    use_threads(threads, load_torch=True)
    if (model is None) == (not from_scratch):
        raise InputError("give either --model RUN (a gauss run) or --from-scratch")
    if model is not None and modalities is not None:
        raise InputError("--modalities is for --from-scratch; a run brings its own")
    if modalities is not None:
        from anomalynav.data.modalities import ModalitySet

        try:
            ModalitySet.parse(modalities)
        except InputError as exc:
            raise InputError(f"--modalities: {exc.problem}") from None
    _existing_dir(sortie, "sortie")
    import statistics

    from anomalynav.online import OnlineSettings, check_online_model, online_sortie

    with naming(None, ONLINE_FLAGS):
        settings = OnlineSettings(buffer_frames=buffer_frames, recent_rows=recent_rows,
                                  replay_rows=replay_rows, prior_weight=prior_weight,
                                  min_rows=min_rows, seed=seed)
    base = None
    if model is not None:
        if not _is_torch_run(model):
            raise InputError("online learning needs a run folder, not an exported model",
                             model)
        check_apart(out, model, "model", inside_ok=True)
        base = _load_detector(_model_path(model), "cpu")
        with naming(model):
            check_online_model(base)
    with naming(sortie, ONLINE_FLAGS):
        summary = online_sortie(base, sortie, out, settings=settings,
                                modalities="RGB+G+N" if modalities is None else modalities,
                                overlays=overlays, progress=progress)
    seconds = [f["seconds"] for f in summary["frames"]]
    typer.echo(f"{len(seconds)} frames, {summary['online']['refits']} refits, median "
               f"{1000 * statistics.median(seconds):.0f} ms per frame; written to {out}")
    metrics = summary["pixel_metrics"]
    if metrics is not None and metrics["overall"] is not None:
        typer.echo(f"pixel AUROC as streamed {metrics['overall']['auroc']:.4f}")


@app.command("map")
def map_(
    inputs: Annotated[list[Path], typer.Argument(
        help="An 'infer' output folder (its score maps are fused, no network is run), or a "
             "run folder written by 'train' (or a model.onnx written by 'export-model') and "
             "a sortie folder (scored on the fly).")],
    out: Annotated[Path, typer.Option("--out", help="Map folder (PNG, arrays, nav2 map).")],
    resolution: Annotated[float, typer.Option(help="Cell size in metres.")] = 0.1,
    every: Annotated[int, typer.Option(help="Fuse every N-th frame.")] = 1,
    frame_id: Annotated[str | None, typer.Option(
        help="Map frame id (default: the sortie's odometry frame, else odom).")] = None,
    device: Annotated[str | None, typer.Option(
        help="With a run folder: device to score on (auto, cpu, cuda, cuda:N, mps; default: "
             "the model's).")] = None,
    target_rate: Annotated[float | None, typer.Option(
        help="Share of the robot's observed foothold cells allowed below the "
             "'untraversable' level (default 0.02).")] = None,
    traversable_logit: Annotated[float | None, typer.Option(
        help="Log-odds from which a cell counts as traversable (default 1.4 = P 0.80).")
                                 ] = None,
    border_px: Annotated[int | None, typer.Option(
        help="Drop pixels within this many pixels of the edge of a frame's scored region "
             "(default 8).")] = None,
    full_confidence_m: Annotated[float | None, typer.Option(
        help="Pixels farther than this count less: confidence = this / depth (default "
             "1.25 m).")] = None,
    full_confidence_cos: Annotated[float | None, typer.Option(
        help="Pixels seen more grazing than this cosine to the surface normal count less; 0 "
             "switches it off (default 0.25).")] = None,
    max_step: Annotated[float | None, typer.Option(
        help="The robot's step limit (m): cells standing more than this above the lowest "
             "cell within 0.2 m are untraversable whatever the detector says; 0 switches it "
             "off (default 0.12).")] = None,
    decisive_range: Annotated[float | None, typer.Option(
        help="Pixels farther than this (m) may show a cell is ground but never mark it "
             "anomalous: only a closer look condemns it; 0 switches it off (default 2)."
    )] = None,
    threads: Threads = None,
    progress: Progress = True,
) -> None:
    """Project every frame's scores to 3D and fuse them into a 2D traversability grid; cells
    are traversable, uncertain or untraversable by a rule calibrated on the robot's own
    footholds (map.json decision, calibration.png)."""
    use_threads(threads, load_torch=len(inputs) == 2 and _is_torch_run(inputs[0]))
    from anomalynav.data.artifacts import check_map_out, read_score_maps
    from anomalynav.pipeline.infer import score_maps
    from anomalynav.pipeline.mapping import MapSettings, build_map, map_errors_line, save_map

    if len(inputs) == 1 and (inputs[0] / "infer.json").is_file():
        source = read_score_maps(inputs[0])
        sortie = source.sortie.root
        check_apart(out, inputs[0], "infer output")
    elif len(inputs) == 2:
        run_dir, sortie = inputs
        _model_path(run_dir)
        _existing_dir(sortie, "sortie")
        check_apart(out, run_dir, "model", inside_ok=True)
    else:
        raise InputError("give an infer output folder, or a run folder and a sortie folder",
                         inputs[0])
    check_map_out(out, sortie)  # before the slow part
    with naming(sortie, MAP_FLAGS):  # --resolution, --every: what they make of this sortie
        settings = MapSettings(resolution=resolution, every=every, frame_id=frame_id,
                               target_rate=target_rate, traversable_logit=traversable_logit,
                               border_px=border_px, full_confidence_m=full_confidence_m,
                               full_confidence_cos=full_confidence_cos,
                               max_step_m=max_step, decisive_range_m=decisive_range)
        if len(inputs) == 2:
            det = _load_detector(run_dir, device)
            source = score_maps(det, sortie, every=every, progress=progress)
        tmap = build_map(source, settings, progress=progress and len(inputs) == 1)
    typer.echo(f"map written to {save_map(tmap, out)}")
    errors = tmap.meta.get("errors")
    if errors:  # a simulated sortie: the map's decisions against the world's truth
        typer.echo(map_errors_line(errors))


#: ``--allow-unknown`` is this ``--unknown-cost``: unknown ground costs 3x sure ground, so a
#: path crosses it rather than detour more than three times as far over sure ground.
ALLOW_UNKNOWN_COST = 3.0


def _cost_model(lethal_p: float | None, free_p: float | None, k: float,
                unknown_cost: float | None, allow_unknown: bool, inflate: float,
                escape: bool) -> CostModel:
    """The ``plan`` options as a CostModel (checked there); ``--allow-unknown`` is
    ``--unknown-cost 3``."""
    from anomalynav.pipeline.planning import CostModel

    if allow_unknown:
        if unknown_cost is not None:
            raise InputError("give --unknown-cost or --allow-unknown (--unknown-cost "
                             f"{ALLOW_UNKNOWN_COST:g}), not both")
        unknown_cost = ALLOW_UNKNOWN_COST
    return CostModel(lethal_p=lethal_p, free_p=free_p, k=k, unknown_cost=unknown_cost,
                     inflate_m=inflate, escape=escape)


@app.command()
def plan(
    map_dir: Annotated[Path, typer.Argument(help="Map folder written by 'map'.")],
    goal: Annotated[str, typer.Option(help="Goal X,Y in the map frame (metres).")],
    out: Annotated[Path, typer.Option("--out", help="Folder for path.csv and plan.png.")],
    start: Annotated[str | None, typer.Option(
        help="Start X,Y in the map frame (metres); default: the robot's first pose, which "
             "'map' records and marks traversable.")] = None,
    lethal_p: Annotated[float | None, typer.Option(
        help="Known cells whose P(traversable) is below this are lethal (impassable). "
             "Default: the map's decision rule (map.json meta decision."
             "untraversable_below), else 0.5.")] = None,
    free_p: Annotated[float | None, typer.Option(
        help="Cells whose P(traversable) is at least this cost the minimum, 1 per metre. "
             "Default: the map's decision.traversable_from, else 0.8 (raised to --lethal-p "
             "if below it).")] = None,
    k: Annotated[float, typer.Option(
        "--k", help="Between --lethal-p and --free-p the cost per metre rises linearly "
                    "from 1 (at --free-p) to 1 + K (at --lethal-p).")] = 20.0,
    unknown_cost: Annotated[float | None, typer.Option(
        help="Cost per metre of unknown (never observed) cells, at least 1. Default: "
             "unknown cells are impassable.")] = None,
    allow_unknown: Annotated[bool, typer.Option(
        "--allow-unknown", help="Shorthand for --unknown-cost 3.")] = False,
    inflate: Annotated[float, typer.Option(
        help="The robot's footprint radius in metres: cells whose centre lies within it of "
             "a lethal cell are impassable too (at most half the map's larger side).")
                       ] = 0.0,
    escape: Annotated[bool, typer.Option(
        help="Let a start within --inflate of a lethal cell leave: the margin's cells within "
             "--inflate of the start cost 1 + K instead of being impassable.")] = True,
) -> None:
    """Least-cost path over the map (scikit-image MCP, 8-connected): lethal and, by default,
    unknown cells impassable; uncertain cells cost more. plan.json records the cost model."""
    from anomalynav.data.artifacts import load_map
    from anomalynav.pipeline.planning import plan as plan_path
    from anomalynav.pipeline.planning import save_plan

    with naming(map_dir):  # options, start, goal, "no path": all about this map
        costs = _cost_model(lethal_p, free_p, k, unknown_cost, allow_unknown, inflate,
                            escape)
        tmap = load_map(map_dir)
        if start is None and "start_xy" not in tmap.meta:
            raise InputError("this map records no robot start pose; give --start X,Y")
        start_xy = _xy(start, "--start") if start is not None else tmap.meta["start_xy"]
        path = plan_path(tmap, start_xy, _xy(goal, "--goal"), costs)
    save_plan(path, tmap, out)
    typer.echo(f"path of {path.length:.2f} m written to {out}")


@app.command()
def navigate(
    run_dir: Annotated[Path | None, typer.Argument(
        help="Run folder written by 'train' or a model.onnx written by 'export-model' "
             "(omit with --truth-labels).")] = None,
    out: Annotated[Path, typer.Option("--out", help="Folder to write (sortie/, map/, "
                                      "path.csv, navigate.json, navigate.png).")] = Path(
        "navigate-output"),
    world_seed: Annotated[int, typer.Option(help="The simulated site world.")] = 0,
    condition: Annotated[str, typer.Option(
        help="sun, twilight, rain, wet or fire.")] = "sun",
    start: Annotated[str | None, typer.Option(
        help="Start X,Y in metres (default: the world route's start).")] = None,
    goal: Annotated[str | None, typer.Option(
        help="Goal X,Y in metres (default: the world route's end).")] = None,
    truth_labels: Annotated[bool, typer.Option(
        help="Fuse the frames' ground-truth labels instead of a model's scores (the upper "
             "bound a perfect detector reaches).")] = False,
    frame_interval: Annotated[float, typer.Option(
        help="Seconds between frames; the robot walks 0.6 m/s.")] = 1.0,
    time_limit: Annotated[float | None, typer.Option(
        help="Give up after this many simulated seconds (at most 3600), checked at each "
             "frame (default: 60 + 3 x the straight distance at walking speed).")] = None,
    footprint: Annotated[float, typer.Option(
        help="Radius (m) around the body where its feet may land: the planner treats each "
             "cell as the worst cell within it.")] = 0.5,
    unknown_cost: Annotated[float, typer.Option(
        help="Cost per metre of ground never observed (sure ground costs 1); the robot "
             "only steps on observed ground.")] = 3.0,
    seed: Annotated[int, typer.Option(help="Gait phase and sensor noise.")] = 0,
    online: Annotated[bool, typer.Option(
        help="Adapt the model (a gauss run) to this walk from its own footholds while it "
             "walks (anomalynav online's learner; the adapted run is written to model/).")
    ] = False,
    decisive_range: Annotated[float | None, typer.Option(
        help="As map's --decisive-range: pixels farther than this (m) never mark a cell "
             "anomalous; 0 switches it off (default 2).")] = None,
    device: ScoringDevice = None,
    threads: Threads = None,
    progress: Progress = True,
) -> None:
    """Walk to a goal in the simulator, closed loop: see, score, map, plan, step; judged
    by where the feet land (footholds on ground-truth hazards, by class)."""
    use_threads(threads, load_torch=run_dir is not None and _is_torch_run(run_dir))
    from anomalynav.navigation.closed_loop import NavigateSettings
    from anomalynav.navigation.navigate import navigate as run_navigation
    from anomalynav.online.learner import OnlineSettings
    from anomalynav.pipeline.planning import CostModel

    with naming(out, NAVIGATE_FLAGS):
        if (run_dir is None) != truth_labels:
            raise InputError("give a run folder, or --truth-labels, not both")
        settings = NavigateSettings(
            world_seed=world_seed, condition=condition,
            start_xy=None if start is None else _xy(start, "--start"),
            goal_xy=None if goal is None else _xy(goal, "--goal"), seed=seed,
            frame_interval_s=frame_interval, time_limit_s=time_limit, footprint_m=footprint,
            costs=CostModel(unknown_cost=unknown_cost),
            online=OnlineSettings(seed=seed) if online else None,
            decisive_range_m=decisive_range)
    if run_dir is not None:
        _model_path(run_dir)
    with naming(None, ENDS_FLAGS):
        result = run_navigation(run_dir, out, settings,
                                device=None if device is None else str(parse_device(device)),
                                progress=progress)
    typer.echo(f"{result['outcome']} ({result['detail'] or 'goal'}): walked "
               f"{result['path_length_m']:.1f} m in {result['sim_time_s']:.0f} s, "
               f"{result['hazard_footholds']} of {result['footholds']} footholds on hazards; "
               f"written to {out}")


@app.command()
def export(
    inputs: Annotated[list[Path], typer.Argument(
        help="An 'infer' output folder and/or a 'map' folder.")],
    to: Annotated[Path, typer.Option("--to", help="Bag to create: NAME.bag (ROS1), "
                                     "NAME.mcap (MCAP) or a folder (ROS2 sqlite3).")],
    bag_format: Annotated[str | None, typer.Option(
        "--format", help="ros1, ros2 or mcap (default: from --to).")] = None,
    sortie: Annotated[Path | None, typer.Option(
        help="Sortie the results came from (default: the one the inputs record).")] = None,
    camera_frame: Annotated[str | None, typer.Option(
        help="Frame id of the masks (default: the sortie's camera frame).")] = None,
    overlays: Annotated[bool, typer.Option(help="Also write the colour overlays.")] = True,
    progress: Progress = True,
) -> None:
    """Results back to a bag: score masks and overlays (Image), the map (OccupancyGrid,
    GridMap), with the input log's frames and stamps, for RViz, Foxglove and nav2."""
    from anomalynav.ros.bag import BAG_FORMATS
    from anomalynav.ros.export import export_folders

    with naming(to):  # --format and the like: about the bag to write
        fmt = None if bag_format is None else _choice(bag_format, BAG_FORMATS, "--format")
        summary = export_folders(inputs, to, fmt=fmt, sortie=sortie, camera_frame=camera_frame,
                                 overlays=overlays, progress=progress)
    parts = [f"{summary['frames']} masks", f"{summary['overlays']} overlays"]
    if summary["map"]:
        parts.append("the map")
    typer.echo(f"{summary['format']} bag written to {to}: {', '.join(parts)}")


@app.command()
def demo(
    out: Annotated[Path, typer.Option("--out", help="Output folder.")] = Path("demo-output"),
    seed: Annotated[int, typer.Option(help="Random seed.")] = 0,
    threads: Threads = None,
    progress: Progress = True,
) -> None:
    """Simulate, extract, train three models, evaluate on five conditions, write a report."""
    use_threads(threads, load_torch=True)
    from anomalynav.apps.demo import run_demo
    from anomalynav.apps.demo_config import DemoConfig

    run_demo(out, DemoConfig(seed=seed), progress=progress)


#: Packages of the ``train`` extra (pyproject.toml): absent from a runtime install.
TRAIN_MODULES = ("torch", "safetensors", "tensorboard", "onnx")


def main(argv: list[str] | None = None) -> int:
    """Entry point: run the CLI, turning bad input into one line and exit code 2.

    Usage errors (a missing option, say) are click's own: usage, message, exit code 2.
    """
    previous = signal.getsignal(signal.SIGTERM)
    in_main_thread = threading.current_thread() is threading.main_thread()
    if in_main_thread:
        signal.signal(signal.SIGTERM, _terminated)
    try:
        app(args=argv)
    except InputError as exc:
        print(f"anomalynav: error: {_one_line(str(exc))}", file=sys.stderr)
        return 2
    except OSError as exc:  # a full disk, a read-only folder: the output the user named
        print(f"anomalynav: error: {_one_line(os_error_line(exc, public_path))}",
              file=sys.stderr)
        return 2
    except Terminated:
        print("anomalynav: terminated (SIGTERM); no partial output was left",
              file=sys.stderr)
        return 128 + signal.SIGTERM
    except ModuleNotFoundError as exc:
        package = (exc.name or "").partition(".")[0]
        if package not in TRAIN_MODULES:
            raise
        print(f"anomalynav: error: this command needs {package}, which the torch-free "
              f"runtime install lacks: pip install 'anomalynav[train]'", file=sys.stderr)
        return 2
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    finally:
        release_threads()
        if in_main_thread:
            signal.signal(signal.SIGTERM, previous)
    return 0


def _one_line(text: str) -> str:
    """An error message on one line: line breaks inside it (a path with a newline in its
    name, say) are shown escaped."""
    return text.replace("\r", "\\r").replace("\n", "\\n")


def _terminated(signum: int, frame: object) -> None:
    """SIGTERM (timeout, Slurm, docker stop, a launch shutdown) ends a command as Ctrl-C
    does: every temporary output is removed on the way out."""
    raise Terminated


if __name__ == "__main__":
    sys.exit(main())
