"""Training loops shared by all methods: presets, one minibatch loop, logging.

Every stage of every method (autoencoder pretraining, Deep SVDD, Real-NVP with a trainable
encoder, Real-NVP on cached features) runs through ``run_stage``: the training data is one
contiguous tensor on the training device, shuffled per epoch by a local generator, cut into
minibatches by indexing (no per-sample Python); Adam with weight decay 0.5e-6 and a
MultiStepLR schedule (x0.1). Per epoch it records the training loss, an optional held-out
loss and an optional monitor AUROC, shows them on a tqdm bar and writes them to TensorBoard
and a JSONL file when a log folder is given. Nothing here selects an epoch or a threshold.

Presets (``PRESETS``):

- ``paper``: FACTS.md section 2 exactly. Adam lr 1e-4, batch 200; pretraining 350 epochs
  (lr x0.1 at 250), main training 150 epochs (x0.1 at 100), SVDD warm-up 10 epochs.
- ``robust`` (default): 8 autoencoder / encoder epochs, 20 flow epochs, with photometric
  augmentation (``models.augment.Photometric``: RGB re-exposed, tinted and noised per patch;
  4 re-exposed copies beside the originals for the flow on cached features; the gauss
  statistics are fitted unaugmented, which measured better there). Chosen on
  the hard validation set (docs/quality.md): sun-only training then holds at twilight and
  in rain, the schedule fits 60 s on 2 cores for 3,000 patches (~6 s per autoencoder
  epoch), and longer training generalised worse there (ae, 30 epochs: mean AUROC 0.869
  against 0.920 with 10).
- ``fast`` (the earlier default): the same schedule shape, compressed for 2 CPU cores.
  With lr 1e-3 and batch 64 (about 3x the paper's updates per epoch at 10x the step size)
  the autoencoder converges in ~30 epochs instead of 350, and the encoder-training stages
  in ~30 instead of 150; the flow on cached 128-d features costs ~0.3 s per epoch, so it
  keeps 100 epochs.
  Milestones and the SVDD warm-up keep the paper's fractions of each stage (5/7, 2/3,
  1/15). Tuned on tests/synthetic.py data: nvp-fixed RGB+G+N on 1,500 patches reached a
  held-out AE error of 0.0038 and AUROC 0.996 (flat vs steps/walls) in 62 s, against 0.0035
  and 0.992 in 749 s with ``paper``; see benchmarks/bench_train.py for timings.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn
from tqdm.auto import tqdm

from anomalynav.errors import InputError
from anomalynav.models.augment import Photometric

#: Bounds on the schedule: far beyond any real run, they refuse typos like 10**30.
MAX_EPOCHS = 1_000_000
MAX_BATCH = 1_000_000
#: Adam weight decay of the paper (Deep SVDD's value).
WEIGHT_DECAY = 0.5e-6
#: Learning-rate factor at every milestone.
GAMMA = 0.1
#: Batch size used when scoring (no gradients), independent of the training batch.
SCORE_BATCH = 512


@dataclass(frozen=True)
class Schedule:
    """One stage's optimiser settings: Adam(lr, weight_decay), MultiStepLR(milestones)."""

    epochs: int
    lr: float
    batch_size: int
    milestones: tuple[int, ...]
    gamma: float = GAMMA
    weight_decay: float = WEIGHT_DECAY


@dataclass(frozen=True)
class Preset:
    """Named training settings; milestones and warm-up are fractions of their stage."""

    name: str
    lr: float
    batch_size: int
    ae_epochs: int          # autoencoder (the `ae` method and the pretraining of `-pre`, fixed)
    epochs: int             # main stage that trains the encoder (svdd*, nvp, nvp-pre)
    fixed_epochs: int       # flow on cached features of a frozen encoder (nvp-fixed)
    ae_milestone: float = 250 / 350
    milestone: float = 100 / 150
    svdd_warmup: float = 10 / 150
    augment: Photometric | None = None


PRESETS: dict[str, Preset] = {
    "paper": Preset("paper", lr=1e-4, batch_size=200, ae_epochs=350, epochs=150,
                    fixed_epochs=150),
    "fast": Preset("fast", lr=1e-3, batch_size=64, ae_epochs=30, epochs=30, fixed_epochs=100),
    "robust": Preset("robust", lr=1e-3, batch_size=64, ae_epochs=8, epochs=8,
                     fixed_epochs=20, augment=Photometric()),
}


@dataclass(frozen=True)
class TrainSettings:
    """Resolved schedules of both stages (what ``model.json`` records)."""

    preset: str
    pretrain: Schedule
    main: Schedule
    svdd_warmup_epochs: int
    #: photometric augmentation of the RGB channels (None: off).
    augment: Photometric | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return asdict(self)


def _schedule(epochs: int, milestone: float, lr: float, batch_size: int) -> Schedule:
    at = round(milestone * epochs)
    return Schedule(epochs=epochs, lr=lr, batch_size=batch_size,
                    milestones=(at,) if 0 < at < epochs else ())


def resolve_settings(preset: str, *, frozen_encoder: bool, epochs: int | None = None,
                     ae_epochs: int | None = None, batch_size: int | None = None,
                     lr: float | None = None) -> TrainSettings:
    """Preset values with the user's overrides; milestones scale with the epoch counts.

    ``epochs`` overrides the main stage (for ``nvp-fixed`` the flow on cached features),
    ``ae_epochs`` the autoencoder stage. Raises ValueError for an unknown preset or a
    non-positive count.
    """
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose from {', '.join(PRESETS)}")
    p = PRESETS[preset]
    main_epochs = epochs if epochs is not None else (p.fixed_epochs if frozen_encoder
                                                     else p.epochs)
    ae_n = ae_epochs if ae_epochs is not None else p.ae_epochs
    lr = p.lr if lr is None else lr
    bs = p.batch_size if batch_size is None else batch_size
    if min(main_epochs, ae_n, bs) < 1 or not 0 < lr < math.inf:
        raise ValueError("epochs, ae_epochs and batch_size must be >= 1 and lr a finite "
                         "number > 0")
    if max(main_epochs, ae_n) > MAX_EPOCHS or bs > MAX_BATCH:
        raise ValueError(f"epochs, ae_epochs must be at most {MAX_EPOCHS} and batch_size at "
                         f"most {MAX_BATCH}")
    return TrainSettings(preset=preset, pretrain=_schedule(ae_n, p.ae_milestone, lr, bs),
                         main=_schedule(main_epochs, p.milestone, lr, bs),
                         svdd_warmup_epochs=round(p.svdd_warmup * main_epochs),
                         augment=p.augment)


class TrainLog:
    """Per-epoch records to TensorBoard (``log_dir``) and ``log_dir/train_log.jsonl``; a
    ``{"note": ...}`` line before them holds facts about the run (``Detector.fit``: its
    thread counts and device).

    With ``log_dir=None`` it only keeps the records in memory (``records``).
    """

    def __init__(self, log_dir: str | Path | None = None) -> None:
        self.records: list[dict[str, Any]] = []
        self.log_dir = None if log_dir is None else Path(log_dir)
        self._writer = None
        self._jsonl = None
        if self.log_dir is not None:
            from torch.utils.tensorboard import SummaryWriter  # slow import: only when used

            self.log_dir.mkdir(parents=True, exist_ok=True)
            self._writer = SummaryWriter(str(self.log_dir))
            self._jsonl = (self.log_dir / "train_log.jsonl").open("a", encoding="utf-8")

    def log(self, record: dict[str, Any]) -> None:
        """Store one epoch record {stage, epoch, train_loss, val_loss, monitor_auroc, ...}."""
        self.records.append(record)
        if self._writer is not None and self._jsonl is not None:
            for key in ("train_loss", "val_loss", "monitor_auroc", "lr"):
                if record.get(key) is not None:
                    self._writer.add_scalar(f"{record['stage']}/{key}", record[key],
                                            record["epoch"])
            self._jsonl.write(json.dumps(record) + "\n")
            self._jsonl.flush()

    def note(self, record: dict[str, Any]) -> None:
        """Store one fact about the run (no epoch), e.g. its thread count, as a JSON line
        (``{"note": ...}``) and a TensorBoard text."""
        if self._writer is not None and self._jsonl is not None:
            self._writer.add_text("run", json.dumps(record))
            self._jsonl.write(json.dumps({"note": record}) + "\n")
            self._jsonl.flush()

    def close(self) -> None:
        """Flush and close the files."""
        if self._writer is not None:
            self._writer.close()
        if self._jsonl is not None:
            self._jsonl.close()
        self._writer = self._jsonl = None


def batched(fn: Callable[[torch.Tensor], torch.Tensor], data: torch.Tensor,
            batch_size: int = SCORE_BATCH) -> torch.Tensor:
    """Apply ``fn`` to ``data`` in batches without gradients; concatenate along dim 0."""
    with torch.no_grad():
        out = [fn(data[i:i + batch_size]) for i in range(0, data.shape[0], batch_size)]
    return torch.cat(out) if out else data.new_zeros((0,))


@dataclass(frozen=True, eq=False)
class Stage:
    """One training stage: what is trained, on which loss, with which schedule and hooks.

    ``loss_fn(batch, epoch)`` is a scalar mean loss; ``val_fn`` (held-out mean loss) and
    ``monitor_fn`` (monitor AUROC, logged only) are called after every epoch.
    """

    name: str
    params: Iterable[nn.Parameter]
    loss_fn: Callable[[torch.Tensor, int], torch.Tensor]
    schedule: Schedule
    val_fn: Callable[[], float] | None = None
    monitor_fn: Callable[[], float] | None = None
    desc: str | None = None


@dataclass(frozen=True, eq=False)
class StageRun:
    """What every stage of one fit shares: the shuffling generator, the log, the bars.

    ``generator``: CPU generator for the per-epoch shuffles (determinism without global
    seeding).
    """

    generator: torch.Generator
    log: TrainLog | None = None
    progress: bool = True


def run_stage(stage: Stage, data: torch.Tensor, run: StageRun) -> list[dict[str, Any]]:
    """Train ``stage.params`` by minibatch Adam on ``stage.loss_fn``.

    Args:
        stage: the stage ("pretrain", "main"); ``stage.desc`` labels the progress bar
            (default its name).
        data: (N, ...) training inputs on the training device (patches or features).
        run: generator, log and progress shared by the fit's stages.
    Returns:
        One record per epoch: stage, epoch, train_loss, val_loss, monitor_auroc, lr, seconds.
    """
    name, schedule = stage.name, stage.schedule
    params = [p for p in stage.params if p.requires_grad]
    opt = torch.optim.Adam(params, lr=schedule.lr, weight_decay=schedule.weight_decay)
    sched = torch.optim.lr_scheduler.MultiStepLR(opt, list(schedule.milestones),
                                                 gamma=schedule.gamma)
    n, bs = data.shape[0], schedule.batch_size
    records: list[dict[str, Any]] = []
    bar = tqdm(range(schedule.epochs), desc=stage.desc or name, unit="epoch",
               disable=not run.progress, dynamic_ncols=True)
    for epoch in bar:
        start = time.perf_counter()
        lr = opt.param_groups[0]["lr"]
        order = torch.randperm(n, generator=run.generator).to(data.device)
        total = torch.zeros((), device=data.device)
        for i in range(0, n, bs):
            batch = data[order[i:i + bs]]
            loss = stage.loss_fn(batch, epoch)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += loss.detach() * batch.shape[0]
        sched.step()
        train_loss = float(total) / max(n, 1)
        val_loss = None if stage.val_fn is None else float(stage.val_fn())
        for what, value in (("loss", train_loss), ("held-out loss", val_loss)):
            if value is not None and not math.isfinite(value):
                raise InputError(f"training diverged: the {name} {what} became {value} at "
                                 f"epoch {epoch} with learning rate {lr:g}; try a lower --lr")
        record: dict[str, Any] = {
            "stage": name, "epoch": epoch, "train_loss": train_loss,
            "val_loss": val_loss,
            "monitor_auroc": None if stage.monitor_fn is None else float(stage.monitor_fn()),
            "lr": lr, "seconds": time.perf_counter() - start}
        records.append(record)
        if run.log is not None:
            run.log.log(record)
        bar.set_postfix({k: f"{v:.4g}" for k, v in record.items()
                         if k in ("train_loss", "val_loss", "monitor_auroc") and v is not None})
    bar.close()
    return records
