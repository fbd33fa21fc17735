"""``Detector``: the paper's eight anomaly detection methods, the gauss baseline and the
ae-gauss default, one estimator.

In the style of scikit-learn / PyOD: ``__init__`` only stores hyperparameters; ``fit``
validates its input once, trains and sets trailing-underscore state; ``score`` returns
(N,) float64 with higher = more anomalous for every method; ``predict`` thresholds it.

The threshold is the ``threshold_quantile`` quantile of the scores of held-out training
patches (a seeded ``val_fraction`` split), i.e. of positives the model never trained on;
the monitor set passed to ``fit`` is only logged and never selects an epoch or threshold.

A saved model is a folder with ``model.safetensors`` (tensors only) and ``model.json``
(everything else, including the tensors' SHA-256 and the pre-processing that turns a raw
frame into the network input); loading never unpickles anything. Fitted state is set in one
place (``Detector.from_fitted`` with a ``FittedState``), for ``fit``, ``load`` and callers
that bring their own weights.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from anomalynav import __version__
from anomalynav.atomic import atomic_file
from anomalynav.data.modalities import ModalitySet, Preprocessing
from anomalynav.data.patchset import PatchSet
from anomalynav.errors import InputError
from anomalynav.jsonfile import finite_number, read_json
from anomalynav.metrics import evaluate_scores
from anomalynav.models.anomaly import AnomalyModel, Architecture, per_sample
from anomalynav.models.augment import Photometric
from anomalynav.models.autoencoder import AutoEncoder, Decoder
from anomalynav.models.description import (
    checked_preprocessing,
    checked_threshold,
    checked_training_data,
)
from anomalynav.models.flow import bad_permutation
from anomalynav.models.gauss import patch_statistics
from anomalynav.models.inputs import checked_patches, checked_stack, finite_scores, frame_scores
from anomalynav.models.methods import (
    DEFAULT_METHOD,
    DEFAULT_PRESET,
    Method,
    check_negatives,
    method_spec,
    parse_device,
)
from anomalynav.models.train import (
    Stage,
    StageRun,
    TrainLog,
    TrainSettings,
    batched,
    resolve_settings,
    run_stage,
)

MODEL_JSON = "model.json"
MODEL_TENSORS = "model.safetensors"
FORMAT = "anomalynav-detector"
#: 4: ``preprocessing.fill_speckles`` (3: absent, read as False: frames scored as they were).
#: 3: ``preprocessing`` records how frames become the network input (1, 2: none recorded,
#: read as the defaults they were made with). 2: ``method`` and
#: ``modalities`` are stored once, at the top level (1: also in ``params``).
FORMAT_VERSION = 4
#: Fewest training patches ``fit`` accepts: the held-out share for the threshold takes at
#: least one, and the flow's standardisation and SVDD's centre need a spread of embeddings
#: (with 2 patches Real-NVP's loss is NaN).
MIN_TRAIN_PATCHES = 10


_Scorer = Callable[[torch.Tensor], torch.Tensor]


def _device(spec: str | torch.device) -> torch.device:
    """The torch device of a spec checked by ``parse_device`` (``auto``: CUDA if present)."""
    text = parse_device(spec)
    if text == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(text)
    if device.type == "cuda" and (not torch.cuda.is_available() or (
            device.index is not None and device.index >= torch.cuda.device_count())):
        raise InputError(f"device {text!r} is not available here ({torch.cuda.device_count()} "
                         f"CUDA devices); use auto or cpu")
    if device.type == "mps" and not torch.backends.mps.is_available():
        raise InputError("device 'mps' is not available here; use auto or cpu")
    return device


@dataclass(frozen=True, eq=False)
class FittedState:
    """Everything a fitted ``Detector`` holds besides its hyperparameters.

    ``model``: the trained network; ``method``: its ``METHODS`` entry; ``preprocessing``:
    how frames become its input (its modalities are the detector's); ``threshold``: score
    above which a patch is anomalous; the rest is what ``model.json`` records of training
    (``threshold_info``: the rule and held-out score quantiles; ``settings``: resolved
    schedules; ``history``: one record per epoch; ``train_summary``: the training data).
    """

    model: AnomalyModel
    method: Method
    preprocessing: Preprocessing
    threshold: float
    threshold_info: dict[str, Any] = field(default_factory=dict)
    settings: dict[str, Any] = field(default_factory=dict)
    history: list[dict[str, Any]] = field(default_factory=list)
    train_summary: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class _Split:
    """A stage's (N, ...) inputs on the training device: training, held-out, monitor pair."""

    train: torch.Tensor
    val: torch.Tensor
    monitor: tuple[torch.Tensor, ...] | None
    #: labelled untraversable patches for the Deep SAD term (None: one-class training).
    negatives: torch.Tensor | None = None


def _scores(model: AnomalyModel, device: torch.device, x: torch.Tensor | np.ndarray
            ) -> np.ndarray:
    """(N,) float64 patch scores; one that overflowed (NaN, +inf) is the most anomalous."""
    with torch.inference_mode():
        out = batched(lambda b: model.score(_as_model_input(b, device)), torch.as_tensor(x))
    return finite_scores(out.double().cpu().numpy())


def _as_model_input(data: torch.Tensor | np.ndarray, device: torch.device) -> torch.Tensor:
    """float32 tensor on ``device``; channels-last for image batches (faster convolutions)."""
    t = torch.as_tensor(data, dtype=torch.float32).to(device)
    return t.contiguous(memory_format=torch.channels_last) if t.dim() == 4 else t


def _heldout_split(n: int, fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Seeded (train, held-out) index split; at least one sample on each side if n > 1."""
    n_val = min(max(round(fraction * n), 1 if fraction > 0 else 0), n - 1)
    perm = np.random.default_rng(seed).permutation(n)
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


def _names_hash(names: tuple[str, ...]) -> str:
    return hashlib.sha256("\n".join(names).encode("utf-8")).hexdigest()


def _sha256(path: Path) -> str:
    with path.open("rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


class Detector:
    """Anomaly detector for (N, C, 32, 32) patches: ``Detector(...).fit(train).score(x)``.

    Args:
        method: one of ``METHODS``: ae, svdd-soft, svdd-hard, svdd-soft-pre,
            svdd-hard-pre, nvp, nvp-pre, nvp-fixed (the paper's), gauss (the baseline: no
            network, no epochs), ae-gauss (the default: ae's error times gauss's distance).
        modalities: e.g. ``"RGB+G+N"``; training and scoring data must have exactly these.
        preset: ``"robust"`` (default: photometric augmentation, a short schedule), ``"fast"``
            (the earlier default) or ``"paper"`` (see anomalynav.models.train).
        epochs, ae_epochs, batch_size, lr: override the preset. ``epochs``: the main stage
            (for ``nvp-fixed`` the flow on cached features); ``ae_epochs``: the autoencoder
            stage, i.e. the pretraining of ``-pre`` / ``nvp-fixed`` and the whole of ``ae``.
        seed: seeds initialisation, split and shuffling, without touching global RNGs.
        device: ``"auto"`` (CUDA when available), ``"cpu"``, ``"cuda"``, ``"cuda:N"``,
            ``"mps"`` (``anomalynav.models.methods.parse_device``).
        n_couplings: Real-NVP coupling layers (paper: 6).
        val_fraction: share of the training patches held out for the threshold.
        threshold_quantile: quantile of held-out scores used as threshold.

    Fitted state (``FittedState``, set by ``from_fitted``): ``model_``, ``method_``,
    ``preprocessing_`` (how frames become the input), ``modalities_``, ``device_``,
    ``threshold_``, ``threshold_info_``, ``history_`` (one record per epoch and stage),
    ``settings_``, ``train_summary_``; ``val_index_`` (indices of the held-out patches;
    after ``fit`` only).
    """

    def __init__(self, method: str = DEFAULT_METHOD, modalities: str | ModalitySet = "RGB+G+N", *,
                 preset: str = DEFAULT_PRESET, epochs: int | None = None,
                 ae_epochs: int | None = None, batch_size: int | None = None,
                 lr: float | None = None, seed: int = 0, device: str = "auto",
                 n_couplings: int = 6, val_fraction: float = 0.1,
                 threshold_quantile: float = 0.95) -> None:
        self.method = method
        self.modalities = modalities
        self.preset = preset
        self.epochs = epochs
        self.ae_epochs = ae_epochs
        self.batch_size = batch_size
        self.lr = lr
        self.seed = seed
        self.device = device
        self.n_couplings = n_couplings
        self.val_fraction = val_fraction
        self.threshold_quantile = threshold_quantile

    _PARAMS = ("method", "modalities", "preset", "epochs", "ae_epochs", "batch_size", "lr",
               "seed", "device", "n_couplings", "val_fraction", "threshold_quantile")

    def get_params(self) -> dict[str, Any]:
        """Hyperparameters as given to ``__init__`` (modalities as a string)."""
        params = {k: getattr(self, k) for k in self._PARAMS}
        params["modalities"] = str(params["modalities"])
        return params

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.get_params().items())
        return f"Detector({args})"

    # ------------------------------------------------------------------ validation
    def _check_params(self) -> tuple[Method, ModalitySet, TrainSettings]:
        spec = method_spec(self.method)
        modalities = ModalitySet.parse(self.modalities)
        if not 0.0 <= self.val_fraction < 1.0:
            raise InputError(f"val_fraction must be in [0, 1), got {self.val_fraction}")
        if not 0.0 < self.threshold_quantile <= 1.0:
            raise InputError(f"threshold_quantile must be in (0, 1], got "
                             f"{self.threshold_quantile}")
        if int(self.n_couplings) < 1:
            raise InputError(f"n_couplings must be >= 1, got {self.n_couplings}")
        if (isinstance(self.seed, bool) or not isinstance(self.seed, int | np.integer)
                or not 0 <= self.seed < 2**63):
            raise InputError(f"seed must be an integer from 0 to 2**63 - 1, got {self.seed!r}")
        try:
            settings = resolve_settings(self.preset, frozen_encoder=spec.frozen,
                                        epochs=self.epochs, ae_epochs=self.ae_epochs,
                                        batch_size=self.batch_size, lr=self.lr)
        except ValueError as exc:
            raise InputError(str(exc)) from exc
        return spec, modalities, settings

    @staticmethod
    def _check_patches(patches: object, modalities: ModalitySet, what: str) -> PatchSet:
        if not isinstance(patches, PatchSet):
            raise InputError(f"{what} must be a PatchSet, got {type(patches).__name__}")
        if patches.modalities != modalities:
            raise InputError(
                f"{what} has modalities {patches.modalities} ({patches.modalities.n_channels} "
                f"channels) but the detector uses {modalities} ({modalities.n_channels}); "
                f"use patches.with_modalities({str(modalities)!r})")
        if len(patches) == 0:
            raise InputError(f"{what} is empty")
        return patches

    def _check_fitted(self) -> None:
        if not hasattr(self, "model_"):
            raise RuntimeError("this Detector is not fitted: call fit() or Detector.load()")

    def _input(self, x: PatchSet | np.ndarray) -> np.ndarray:
        """Validate scoring input against the model (``inputs.checked_patches``)."""
        return checked_patches(x, self.modalities_)

    # ------------------------------------------------------------------ training
    def fit(self, train: PatchSet, monitor: tuple[PatchSet, PatchSet] | None = None,
            log_dir: str | Path | None = None, progress: bool = True, *,
            negatives: PatchSet | None = None) -> Detector:
        """Train on traversable patches; set the threshold from a held-out share of them.

        Args:
            train: positive (traversable) patches with this detector's modalities.
            negatives: optional labelled untraversable patches (a handful: 10-100). The ae
                and svdd methods add Deep SAD's term (Ruff et al., ICLR 2020; ``sad_term``)
                to the stage that trains the score, which pushes their reconstruction
                error or distance up; the threshold is still a quantile of held-out
                positives. Other methods refuse them.
            monitor: optional (positive, negative) patch sets whose AUROC under each stage's
                own score (pretraining: reconstruction error) is logged per epoch
                (TensorBoard / JSONL / ``history_`` only; it never selects anything).
            log_dir: folder for TensorBoard events and ``train_log.jsonl``.
            progress: show one tqdm bar per training stage.
        Returns:
            self, fitted.
        """
        spec, modalities, settings = self._check_params()
        train = self._check_patches(train, modalities, "training data")
        if len(train) < MIN_TRAIN_PATCHES:
            raise InputError(f"training data has {len(train)} patches; a detector needs at "
                             f"least {MIN_TRAIN_PATCHES}")
        if monitor is not None:
            if len(monitor) != 2:
                raise InputError("monitor must be a (positive, negative) pair of PatchSets")
            monitor = (self._check_patches(monitor[0], modalities, "monitor positives"),
                       self._check_patches(monitor[1], modalities, "monitor negatives"))
        if negatives is not None:
            check_negatives(spec)
            negatives = self._check_patches(negatives, modalities, "negatives")
        device = _device(self.device)
        train_idx, val_idx = _heldout_split(len(train), self.val_fraction, self.seed)
        x_all = train.x
        split = _Split(_as_model_input(x_all[train_idx], device),
                       _as_model_input(x_all[val_idx], device),
                       None if monitor is None else tuple(_as_model_input(m.x, device)
                                                          for m in monitor),
                       None if negatives is None else _as_model_input(negatives.x, device))
        augment = settings.augment if modalities.channel_names[0] == "R" else None
        threads = {"threads": torch.get_num_threads(),
                   "interop_threads": torch.get_num_interop_threads()}
        log = TrainLog(log_dir)
        log.note({**threads, "device": str(device)})
        model, history = self._train(spec, settings, augment, split, device, log, progress)
        model.eval()
        model.requires_grad_(False)
        held = split.val if len(val_idx) else split.train
        if model.fused:
            with torch.inference_mode():
                pairs = batched(lambda b: torch.stack(model.components(b), dim=1), held)
                model.fusion_ref.copy_(pairs.median(dim=0).values)
        scores = _scores(model, device, held)
        threshold_info = {
            "rule": ("quantile of held-out training (positive) scores" if len(val_idx)
                     else "quantile of training scores (val_fraction=0: nothing held out)"),
            "quantile": float(self.threshold_quantile), "n_scores": len(scores),
            "val_fraction": float(self.val_fraction), "split_seed": int(self.seed),
            "score_quantiles": _score_quantiles(scores)}
        self._adopt(FittedState(
            model, spec, Preprocessing(modalities, normals_window=train.normals_window,
                                       fill_speckles=train.fill_speckles),
            float(np.quantile(scores, self.threshold_quantile)), threshold_info,
            settings.to_dict(), history,
            {"n_patches": len(train), "n_train": len(train_idx),
             "n_heldout": len(val_idx), **threads, "names_sha256": _names_hash(train.names),
             "modalities": str(modalities),
             "centre_depth_m": _centre_depth_quantiles(train),
             "n_negatives": 0 if negatives is None else len(negatives),
             **({} if negatives is None else {
                 "negatives_sha256": _names_hash(negatives.names),
                 "negatives_rule": f"Deep SAD: + {ETA} * mean r^2 / (score + {EPS} r), r "
                                   f"the batch's mean positive score"})}))
        self.val_index_ = val_idx
        return self

    def _train(self, spec: Method, settings: TrainSettings, augment: Photometric | None,
               split: _Split, device: torch.device, log: TrainLog, progress: bool
               ) -> tuple[AnomalyModel, list[dict[str, Any]]]:
        """Build and train the model of ``spec`` under a forked, seeded torch RNG;
        ``augment`` re-exposes the RGB channels of every training batch (None: off)."""
        fork = ([torch.cuda.current_device() if device.index is None else device.index]
                if device.type == "cuda" else [])
        channels = int(split.train.shape[1])
        try:
            with torch.random.fork_rng(devices=fork):
                torch.manual_seed(self.seed)
                run = StageRun(torch.Generator().manual_seed(self.seed), log, progress)
                jitter = _Jitter(augment, run.generator)
                model = AnomalyModel(Architecture(channels, spec.head, soft=spec.soft,
                                                  n_couplings=int(self.n_couplings),
                                                  fuse_gauss=spec.fuse_gauss))
                model = model.to(device, memory_format=torch.channels_last)
                history: list[dict[str, Any]] = []
                if model.gauss is not None:
                    history += _fit_gauss(model, split, log)
                if spec.pretrain:
                    ae = (model.autoencoder() if spec.head == "ae" else AutoEncoder(
                        model.encoder, Decoder(channels).to(
                            device, memory_format=torch.channels_last)))
                    negs = split.negatives if spec.head == "ae" else None
                    stage = Stage("pretrain", ae.parameters(),
                                  lambda b, e, ae=ae, negs=negs: _ae_loss(ae, b, negs,
                                                                          jitter),
                                  settings.pretrain,
                                  desc=f"{spec.name} pretrain")
                    history += _stage(stage, ae.loss, ae.loss, split, run)
                if spec.head in ("svdd", "nvp"):
                    history += _train_head(spec, model, settings, split, run, jitter)
        finally:
            log.close()
        return model, history

    @classmethod
    def from_fitted(cls, state: FittedState, **params: Any) -> Detector:
        """A fitted Detector holding ``state``, on ``params["device"]`` (default ``auto``).

        ``params``: the other hyperparameters of ``__init__`` (method and modalities come
        from the state). The one way fitted state is set: ``fit`` and ``load`` use it too.
        """
        det = cls(method=state.method.name, modalities=str(state.preprocessing.modalities),
                  **params)
        det._check_params()
        det._adopt(state)
        return det

    def _adopt(self, state: FittedState) -> None:
        """Set the trailing-underscore state; the model goes to this detector's device in
        eval mode, channels-last, without gradients."""
        self.device_ = _device(self.device)
        self.model_ = state.model.to(self.device_, memory_format=torch.channels_last).eval()
        self.model_.requires_grad_(False)
        self.method_ = state.method
        self.preprocessing_ = state.preprocessing
        self.modalities_ = state.preprocessing.modalities
        self.threshold_ = float(state.threshold)
        self.threshold_info_ = state.threshold_info
        self.settings_ = state.settings
        self.history_ = state.history
        self.train_summary_ = state.train_summary

    # ------------------------------------------------------------------ scoring
    def score(self, x: PatchSet | np.ndarray) -> np.ndarray:
        """Anomaly scores, higher = more anomalous: (N, C, 32, 32) or PatchSet -> (N,) float64.

        ae: mean squared reconstruction error; svdd: ||f(x) - c||^2 (soft: minus R^2);
        nvp: -log p(f(x)). Always finite: a score that overflows is reported as the largest
        float (most anomalous: what cannot be judged is not traversable).
        """
        self._check_fitted()
        return _scores(self.model_, self.device_, self._input(x))

    def predict(self, x: PatchSet | np.ndarray) -> np.ndarray:
        """(N,) bool: True = anomalous (score above ``threshold_``)."""
        return self.score(x) > self.threshold_

    def score_image(self, stack: np.ndarray, valid: np.ndarray | None = None, *,
                    cell_step: int = 1) -> np.ndarray:
        """Dense per-pixel anomaly map of one frame, aligned with the input.

        The networks are fully convolutional: one pass gives a score per 32x32 receptive
        field at a stride of 4 px (output stride 4), identical to ``score`` of the patch
        cut at that centre. Cell (i, j) is placed at pixel (u, v) = (4j + 16, 4i + 16), the
        centre pixel of its patch as ``anomalynav.pipeline.extract.cut_patches`` cuts patches, and
        the cells are upsampled bilinearly to pixels (``anomalynav.models.cells``). Pixels without
        a full 32x32 patch around them (the image border: 16 px top/left, 15 px bottom/
        right, up to 3 px more if H or W is not a multiple of 4) are NaN = unknown, and so
        are the pixels where ``valid`` is False (pass the depth mask: invalid depth is
        unknown, never traversable). Runs under ``torch.inference_mode``, channels-last, on
        the fast dense paths of ``AnomalyModel.score_cells``.

        Args:
            stack: (C, H, W) float32 frame stack made by this model's pre-processing
                (``frame_input``), finite, H and W >= 32.
            valid: optional (H, W) bool mask; False pixels become NaN.
            cell_step: score every n-th cell along each axis and interpolate the rest
                (the learned heads; gauss scores all): about n^2 times faster, for maps
                whose cells are coarser than 4 n px (at 2 m a D435 cell of stride 8 is 4 cm).
        Returns:
            (H, W) float32 anomaly scores (higher = more anomalous), NaN = unknown.
        """
        self._check_fitted()
        arr = checked_stack(stack, self.modalities_, valid, cell_step)
        x = _as_model_input(arr[None], self.device_)
        cells = self.model_.score_cells(x, cell_step)[0].float().cpu().numpy()
        return frame_scores(cells, arr.shape[1:], valid)

    def frame_input(self, rgb: np.ndarray | None, depth: np.ndarray | None,
                    K: np.ndarray | None, R_world_camera: np.ndarray | None
                    ) -> tuple[np.ndarray, np.ndarray]:
        """Network input of one raw frame by this model's recorded pre-processing.

        Args:
            rgb: (H, W, 3) uint8 R,G,B (for RGB); depth: (H, W) float32 z-depth, metres,
                0 = invalid; K: 3x3 camera matrix of the depth image; R_world_camera: 3x3
                rotation from the camera's optical frame into the gravity-aligned world.
        Returns:
            (C, H, W) float32 stack for ``score_image`` and its (H, W) bool validity
            (``Preprocessing.frame_input``: modalities and FALS window from model.json).
        """
        self._check_fitted()
        return self.preprocessing_.frame_input(rgb, depth, K, R_world_camera)

    # ------------------------------------------------------------------ persistence
    def description(self) -> dict[str, Any]:
        """What model.json records of this fitted model (beside its tensors' hash)."""
        self._check_fitted()
        model: AnomalyModel = self.model_
        ms: ModalitySet = self.modalities_
        desc: dict[str, Any] = {
            "format": FORMAT, "format_version": FORMAT_VERSION, "package_version": __version__,
            "method": self.method_.name, "method_title": self.method_.title,
            "modalities": str(ms), "n_channels": ms.n_channels,
            "channel_names": list(ms.channel_names),
            "preprocessing": self.preprocessing_.to_dict(),
            "architecture": model.architecture,
            "score": {"ae": ("log(error / e50) + log(gauss distance / d50), e50 and d50 the "
                             "held-out positives' medians (tensor fusion_ref)" if model.fused
                             else "mean squared reconstruction error"),
                      "svdd": "||f(x) - c||^2" + (" - R^2" if self.method_.soft else ""),
                      "nvp": "-log p(f(x))",
                      "gauss": "squared Mahalanobis distance of per-channel patch mean and "
                               "std (Ledoit-Wolf)"}[model.head] + " (higher = more anomalous)",
            "params": {k: v for k, v in self.get_params().items()
                       if k not in _STORED_ONCE},
            "training": self.settings_,
            "threshold": {"value": self.threshold_, **self.threshold_info_},
            "training_data": self.train_summary_, "history": self.history_}
        if model.svdd is not None:
            desc["svdd"] = {"center": "tensor svdd.center in model.safetensors",
                            "radius": float(model.svdd.radius),
                            "radius_tensor": "svdd.radius", "nu": model.svdd.nu}
        if model.gauss is not None:
            desc["gauss"] = "tensors gauss.mean, gauss.precision in model.safetensors"
        if model.flow is not None:
            desc["standardisation"] = "tensors flow.mean, flow.std in model.safetensors"
        return desc

    def save(self, folder: str | Path) -> Path:
        """Write ``folder/model.safetensors`` and ``folder/model.json``; returns ``folder``.

        Each file is written atomically (temporary name, then rename), the tensors first and
        the description last; the description records the tensors' SHA-256, so a torn pair
        (a crash between the two renames) is refused by ``load``. Other files in the folder
        (e.g. a run's ``logs/``) are left alone.
        """
        from safetensors.torch import save_file

        self._check_fitted()
        tensors = {k: v.detach().cpu().contiguous() for k, v in self.model_.state_dict().items()}
        folder = Path(folder)
        with atomic_file(folder / MODEL_TENSORS) as tmp:
            save_file(tensors, str(tmp), metadata={"format": FORMAT})
            digest = _sha256(tmp)
        desc = {**self.description(), "tensors_sha256": digest}
        with atomic_file(folder / MODEL_JSON) as tmp:
            tmp.write_text(json.dumps(desc, indent=1, allow_nan=False) + "\n", encoding="utf-8")
        return folder

    @classmethod
    def load(cls, folder: str | Path, device: str | None = None) -> Detector:
        """Read a folder written by ``save`` (no unpickling); ``device`` overrides the saved one.

        Raises InputError naming the file when a file is missing or damaged, or when the
        tensors do not match the architecture in ``model.json``.
        """
        folder = Path(folder)
        jpath = folder / MODEL_JSON
        desc = _read_description(jpath)
        try:
            params, spec, preprocessing = _checked_identity(desc)
            cls(method=spec.name, modalities=str(preprocessing.modalities),
                **params)._check_params()
            arch = _checked_model(desc, spec, preprocessing.modalities)
            threshold_value, threshold = checked_threshold(desc["threshold"])
            extras = {key: _checked_type(desc, key, kind) for key, kind in
                      (("training", dict), ("history", list))}
            extras["training_data"] = checked_training_data(desc.get("training_data", {}))
        except InputError as exc:
            raise InputError(f"not a valid detector description ({exc.problem})",
                             jpath) from None
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise InputError(f"not a valid detector description ({type(exc).__name__}: "
                             f"{exc})", jpath) from None
        model = _load_tensors(arch, folder / MODEL_TENSORS, desc.get("tensors_sha256"))
        if device is not None:
            params["device"] = device
        state = FittedState(model, spec, preprocessing, threshold_value, threshold,
                            extras["training"], extras["history"], extras["training_data"])
        return cls.from_fitted(state, **params)


#: Hyperparameters stored once at the top level of model.json, not again in ``params``.
_STORED_ONCE = ("method", "modalities")


def _checked_type(desc: dict[str, Any], key: str, kind: type) -> Any:
    """``desc[key]`` (default: an empty ``kind``), which must be a ``kind``."""
    value = desc.get(key, kind())
    if not isinstance(value, kind):
        raise InputError(f"{key!r} must be a JSON {'object' if kind is dict else 'list'}")
    return value


def _checked_identity(desc: dict[str, Any]) -> tuple[dict[str, Any], Method, Preprocessing]:
    """(other hyperparameters, method, pre-processing), checked against each other.

    The channel count and names recorded beside the modalities must be theirs, so a
    modality set edited to another one with as many channels is refused, not misread.
    Files before format 3 record no pre-processing: they were made with the defaults.
    """
    spec = method_spec(desc["method"])
    if not isinstance(desc["modalities"], str):
        raise InputError(f"modalities must be a string, got {desc['modalities']!r}")
    modalities = ModalitySet.parse(desc["modalities"])
    if (desc.get("n_channels") != modalities.n_channels
            or desc.get("channel_names") != list(modalities.channel_names)):
        raise InputError(f"modalities {modalities} do not match the recorded channels "
                         f"{desc.get('channel_names')!r}")
    params = dict(_checked_type(desc, "params", dict))
    for key in _STORED_ONCE:  # format 1 stored them twice: both must agree
        if key in params and str(params.pop(key)) != str(desc[key]):
            raise InputError(f"{key!r} differs between the top level and 'params'")
    unknown = sorted(set(params) - set(Detector._PARAMS))
    if unknown:
        raise InputError(f"unknown parameters {unknown}")
    for key in ("epochs", "ae_epochs", "batch_size", "lr"):
        if params.get(key) is not None:
            finite_number(params[key], f"params.{key}")
    for key in ("preset", "device"):
        if key in params and not isinstance(params[key], str):
            raise InputError(f"params.{key} must be a string, got {params[key]!r}")
    for key in ("seed", "n_couplings"):
        if key in params and (isinstance(params[key], bool) or not isinstance(params[key], int)):
            raise InputError(f"params.{key} must be an integer, got {params[key]!r}")
    for key in ("val_fraction", "threshold_quantile"):
        if key in params:
            finite_number(params[key], f"params.{key}")
    if desc["format_version"] < 3:
        return params, spec, Preprocessing(modalities, fill_speckles=False)
    return params, spec, checked_preprocessing(desc.get("preprocessing"), modalities)


#: Largest architecture sizes a model file may ask for: far above the paper's (7 channels,
#: 128 features, 6 couplings of width 256), small enough to build before the tensors are read.
_ARCH_MAX = {"in_channels": 64, "feature_dim": 4096, "n_couplings": 64, "hidden": 4096}


def _checked_model(desc: dict[str, Any], spec: Method, modalities: ModalitySet
                   ) -> Architecture:
    """The recorded architecture, which must be the method's."""
    arch = _checked_type(desc, "architecture", dict)
    if arch.get("head") != spec.head:
        raise InputError(f"architecture head {arch.get('head')!r} is not the {spec.name} "
                         f"method's {spec.head!r}")
    if spec.head == "svdd" and arch.get("soft") is not spec.soft:
        raise InputError(f"architecture soft={arch.get('soft')!r} does not fit {spec.name}")
    if spec.head == "ae" and bool(arch.get("fuse_gauss", False)) is not spec.fuse_gauss:
        raise InputError(f"architecture fuse_gauss={arch.get('fuse_gauss')!r} does not fit "
                         f"{spec.name}")
    if arch.get("in_channels") != modalities.n_channels:
        raise InputError(f"architecture has {arch.get('in_channels')!r} input channels, "
                         f"modalities {modalities} have {modalities.n_channels}")
    for key, value in arch.items():
        if key == "head" or isinstance(value, bool):
            continue
        if finite_number(value, f"architecture.{key}") <= 0 and key != "negative_slope":
            raise InputError(f"architecture.{key} must be positive, got {value!r}")
        if key in _ARCH_MAX and (not isinstance(value, int) or value > _ARCH_MAX[key]):
            raise InputError(f"architecture.{key} must be an integer of at most "
                             f"{_ARCH_MAX[key]}, got {value!r}")
    return Architecture.from_dict(arch)


#: Quantiles of the held-out scores recorded in ``threshold_info_`` (their spread sets the
#: probability ramp of anomalynav.pipeline.mapping).
SCORE_QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95, 0.99)


def _score_quantiles(scores: np.ndarray) -> dict[str, float]:
    """{"q05": ..., "q50": ...} of the held-out scores used for the threshold."""
    values = np.quantile(scores, SCORE_QUANTILES)
    return {f"q{round(100 * q):02d}": float(v) for q, v in zip(SCORE_QUANTILES, values,
                                                                 strict=True)}


def _centre_depth_quantiles(train: PatchSet) -> dict[str, float] | None:
    """Quantiles of the training patches' centre depth (m): the range the model knows."""
    z = train.centre_depth
    z = z[np.isfinite(z) & (z > 0)]
    if z.size == 0:
        return None
    qs = (0.01, 0.5, 0.95, 0.99)
    return {f"q{round(100 * q):02d}": float(v) for q, v in zip(qs, np.quantile(z, qs),
                                                                 strict=True)}


def _read_description(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise InputError("missing model description (a model folder holds model.json and "
                         "model.safetensors, as written by Detector.save)", path)
    desc = read_json(path, what="model description", max_bytes=16 * 2**20)
    if not isinstance(desc, dict) or desc.get("format") != FORMAT:
        raise InputError(f"not an anomalynav detector description (format != {FORMAT!r})",
                         path)
    if not isinstance(desc.get("format_version"), int) or desc["format_version"] > FORMAT_VERSION:
        raise InputError(f"unsupported model format version {desc.get('format_version')!r} "
                         f"(this anomalynav reads up to {FORMAT_VERSION})", path)
    return desc


#: safetensors' names of the dtypes a model's tensors have.
_SAFETENSORS_DTYPES = {torch.float32: "F32", torch.float64: "F64", torch.float16: "F16",
                       torch.bfloat16: "BF16", torch.int64: "I64", torch.int32: "I32",
                       torch.uint8: "U8", torch.bool: "BOOL"}


def _check_header(arch: Architecture, path: Path) -> None:
    """InputError unless the file's tensor names, shapes and dtypes (read from its header
    alone) are those of ``arch``'s model, built on the meta device: a model.json asking
    for a huge network is refused before any memory is given to it."""
    from safetensors import SafetensorError, safe_open

    with torch.device("meta"):
        shapes = AnomalyModel(arch).state_dict()
    expected = {k: (tuple(v.shape), _SAFETENSORS_DTYPES.get(v.dtype, str(v.dtype)))
                for k, v in shapes.items()}
    try:
        with safe_open(str(path), framework="pt") as f:
            found = {k: (tuple(f.get_slice(k).get_shape()), f.get_slice(k).get_dtype())
                     for k in f.keys()}  # noqa: SIM118 (safe_open is no mapping)
    except (OSError, SafetensorError, ValueError, RuntimeError) as exc:
        raise InputError(f"damaged model weights ({exc})", path) from exc
    if expected != found:
        missing = sorted(set(expected) - set(found))
        extra = sorted(set(found) - set(expected))
        wrong = sorted(k for k in set(expected) & set(found) if expected[k] != found[k])
        raise InputError("tensors do not match the architecture in model.json "
                         f"(missing {missing[:3]}, unexpected {extra[:3]}, "
                         f"wrong shape/dtype {wrong[:3]})", path)


def _load_tensors(arch: Architecture, path: Path, sha256: str | None) -> AnomalyModel:
    """The model of ``arch`` with the weights of ``path``, each checked: the recorded
    hash, the header against the architecture, finite values, valid permutations."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    if not path.is_file():
        raise InputError("missing model weights", path)
    if sha256 is not None and _sha256(path) != sha256:
        raise InputError(f"damaged model weights: SHA-256 differs from the one recorded in "
                         f"{MODEL_JSON} (truncated, edited or from another save)", path)
    _check_header(arch, path)
    try:
        tensors = load_file(str(path))
    except (OSError, SafetensorError, ValueError, RuntimeError) as exc:
        raise InputError(f"damaged model weights ({exc})", path) from exc
    damaged = sorted(k for k, v in tensors.items() if not bool(torch.isfinite(v).all()))
    if damaged:
        raise InputError(f"damaged model weights: tensor {damaged[0]!r} holds NaN or infinite "
                         f"values ({len(damaged)} such tensors)", path)
    bad = bad_permutation(tensors)
    if bad is not None:
        raise InputError(f"damaged model weights: {bad!r} is not a permutation of the "
                         "features, or not the inverse of its coupling's", path)
    model = AnomalyModel(arch)
    model.load_state_dict(tensors, strict=True)
    return model


def _stage(stage: Stage, val_loss: _Scorer, score: _Scorer, split: _Split, run: StageRun
           ) -> list[dict[str, Any]]:
    """Run ``stage`` on ``split.train`` with held-out loss (``val_loss``) and monitor AUROC
    (``score``) hooks; both are per-sample functions of a batch."""
    def val_fn() -> float:
        return float(batched(val_loss, split.val).mean())

    def monitor_fn() -> float:
        assert split.monitor is not None
        pos, neg = (batched(score, m).double().cpu().numpy() for m in split.monitor)
        return evaluate_scores(pos, neg)["auroc"]

    hooked = dataclasses.replace(stage, val_fn=val_fn if len(split.val) else None,
                                 monitor_fn=None if split.monitor is None else monitor_fn)
    return run_stage(hooked, split.train, run)


@dataclass(frozen=True, eq=False)
class _Jitter:
    """A training batch, re-exposed by ``augment`` (identity when None), and the training
    set with ``augment.copies`` re-exposed copies for the flow on cached features. The
    gauss statistics are fitted unaugmented: on the validation set the re-exposed copies
    lowered the gauss AUROC in rain (0.855 against 0.869)."""

    augment: Photometric | None
    generator: torch.Generator

    def __call__(self, batch: torch.Tensor) -> torch.Tensor:
        return batch if self.augment is None else self.augment(batch, self.generator)

    def features(self, fn: _Scorer, x: torch.Tensor) -> torch.Tensor:
        """``fn`` (batch -> (B, D)) of ``x`` and of each re-exposed copy, concatenated."""
        copies = 0 if self.augment is None else self.augment.copies
        return torch.cat([batched(fn, x), *(batched(lambda b: fn(self(b)), x)
                                            for _ in range(copies))])


#: Deep SAD's weight and offset for labelled negatives (``methods.NEGATIVE_HEADS``).
ETA = 1.0
EPS = 1e-6


def sad_term(reference: torch.Tensor, score: _Scorer, negatives: torch.Tensor | None,
             jitter: _Jitter) -> torch.Tensor | float:
    """Deep SAD's term for labelled anomalies: ETA * mean r^2 / (score + EPS r) over the
    (re-exposed) ``negatives``, r the positives' mean score (detached) so that the term has
    the loss's scale: it equals r when a negative scores like the average positive and
    falls as negatives score higher (bounded, unlike -score). ``score``: batch -> (B,),
    non-negative. 0 without negatives."""
    if negatives is None:
        return 0.0
    r = reference.detach().clamp_min(EPS)
    return ETA * (r * r / (score(jitter(negatives)) + EPS * r)).mean()


def _ae_loss(ae: AutoEncoder, batch: torch.Tensor, negatives: torch.Tensor | None,
             jitter: _Jitter) -> torch.Tensor:
    """Mean reconstruction error of the re-exposed batch, plus Deep SAD's term."""
    errors = ae.loss(jitter(batch))
    return errors.mean() + sad_term(errors.mean(), ae.loss, negatives, jitter)


def _fit_gauss(model: AnomalyModel, split: _Split, log: TrainLog) -> list[dict[str, Any]]:
    """Fit the gauss head on the training split's statistics; one record: the mean
    squared Mahalanobis distance per dimension of the training and held-out patches (and
    the monitor AUROC, logged only)."""
    assert model.gauss is not None
    start = time.perf_counter()
    gauss = model.gauss
    gauss.fit(batched(lambda b: patch_statistics(b).flatten(1), split.train))
    dim = float(gauss.mean.numel())

    def distance(b: torch.Tensor) -> torch.Tensor:
        return per_sample(gauss.score_map(b))

    with torch.inference_mode():
        losses = [float(batched(distance, x).mean()) / dim if len(x) else None
                  for x in (split.train, split.val)]
        auroc = None if split.monitor is None else evaluate_scores(
            *(batched(distance, m).double().cpu().numpy() for m in split.monitor))["auroc"]
    record = {"stage": "fit", "epoch": 1, "train_loss": losses[0], "val_loss": losses[1],
              "monitor_auroc": auroc, "seconds": time.perf_counter() - start}
    log.log(record)
    return [record]


def _train_head(spec: Method, model: AnomalyModel, settings: TrainSettings, split: _Split,
                run: StageRun, jitter: _Jitter) -> list[dict[str, Any]]:
    """Main stage of the svdd / nvp methods (with a trainable or frozen encoder).

    A frozen encoder embeds the training, held-out and monitor patches once; the head is
    then trained on the cached (N, 128) features. Otherwise the head's loss is taken
    through the encoder and both are trained. The SVDD centre / flow standardisation come
    from an initial forward pass over the training split.
    """
    if spec.frozen:
        model.encoder.requires_grad_(False)
        def rows(b: torch.Tensor) -> torch.Tensor:
            return model.encoder(b).flatten(1)

        def encode(x: torch.Tensor) -> torch.Tensor:
            return batched(rows, x)
        split = _Split(jitter.features(rows, split.train), encode(split.val),
                       None if split.monitor is None else tuple(encode(m)
                                                                for m in split.monitor))
        embed: _Scorer = torch.nn.Identity()
    else:
        embed = model.encoder
    y0 = batched(lambda b: embed(b).flatten(1), split.train)
    if model.svdd is not None:
        model.svdd.set_center(y0)
    if model.flow is not None:
        model.flow.set_standardisation(y0)
    warmup = settings.svdd_warmup_epochs

    def neg_distance(x: torch.Tensor) -> torch.Tensor:
        assert model.svdd is not None
        return per_sample(model.svdd.distance(embed(x)))

    def loss_fn(batch: torch.Tensor, epoch: int) -> torch.Tensor:
        y = embed(batch if spec.frozen else jitter(batch))
        loss = per_sample(model.head_loss(y)).mean()
        if model.svdd is not None and split.negatives is not None:
            loss = loss + sad_term(per_sample(model.svdd.distance(y)).mean(), neg_distance,
                                   split.negatives, jitter)
        if model.svdd is not None and epoch >= warmup:
            model.svdd.update_radius(model.svdd.distance(y))
        return loss

    stage = Stage("main", model.parameters(), loss_fn, settings.main,
                  desc=f"{spec.name} main")
    with _single_thread(spec.frozen and split.train.device.type == "cpu"):
        return _stage(stage, lambda b: per_sample(model.head_loss(embed(b))),
                      lambda b: per_sample(model.head_score(embed(b))), split, run)


@contextlib.contextmanager
def _single_thread(enabled: bool) -> Iterator[None]:
    """One intra-op thread while training a head on cached (N, 128) features.

    Those GEMMs are too small to gain from threads, and on a busy machine OpenMP's
    barriers between two threads made this stage over 10x slower (measured here).
    """
    before = torch.get_num_threads()
    if enabled:
        torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


__all__ = ["FORMAT", "FORMAT_VERSION", "MIN_TRAIN_PATCHES", "MODEL_JSON", "MODEL_TENSORS",
           "SCORE_QUANTILES", "Detector", "FittedState"]
