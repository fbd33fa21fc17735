"""Score with an exported model on ONNX Runtime: no torch (``pip install anomalynav[runtime]``).

``OnnxDetector`` reads a graph written by ``anomalynav export-model`` (``deploy.export``)
and answers like a fitted ``Detector`` where the stages after training ask: ``score`` of
patches, ``score_image`` of a frame stack, ``frame_input`` of a raw frame, ``threshold_``
and the description recorded at training. Inputs are checked, scores made finite and
cells placed on pixels by the same functions as the torch backend (``models.inputs``), so
``infer``, ``map`` and ``navigate`` accept either.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from anomalynav.cores import current_threads
from anomalynav.data.modalities import ModalitySet
from anomalynav.data.patchset import PatchSet
from anomalynav.errors import InputError, check_regular
from anomalynav.models.cells import CENTRE_OFFSET, PATCH, STRIDE
from anomalynav.models.description import (
    checked_preprocessing,
    checked_threshold,
    checked_training_data,
)
from anomalynav.models.inputs import (
    ScoringModel,
    checked_cell_step,
    checked_patches,
    checked_stack,
    finite_scores,
    frame_scores,
)
from anomalynav.models.methods import Method, method_spec

__all__ = ["ONNX_FORMAT", "ONNX_FORMAT_VERSION", "ONNX_META_KEY", "ONNX_SUFFIX",
           "OnnxDetector", "check_onnx_file", "load_model", "onnx_runtime"]

#: File suffix that selects this backend wherever a model is given.
ONNX_SUFFIX = ".onnx"
#: ``format`` and version of the JSON an exported graph carries, and its metadata key.
ONNX_FORMAT, ONNX_FORMAT_VERSION, ONNX_META_KEY = "anomalynav.onnx", 1, "anomalynav"


def onnx_runtime() -> ModuleType:
    """The ``onnxruntime`` module, its telemetry off unless the user set
    ``ORT_DISABLE_TELEMETRY`` themselves: since 1.29 ONNX Runtime on Linux uploads usage events
    to Microsoft by default and writes a device-id file (``$TMPDIR/.ses``) at import, which a
    robot scoring frames has no business doing."""
    os.environ.setdefault("ORT_DISABLE_TELEMETRY", "1")
    import onnxruntime

    return onnxruntime


def check_onnx_file(path: str | Path) -> Path:
    """``path`` as a Path if it names an existing regular file; InputError naming it
    otherwise (the one check of an ``.onnx`` argument, before anything is loaded)."""
    path = Path(path)
    if not path.exists():
        raise InputError("missing ONNX model file", path)
    check_regular(path, "ONNX model")
    return path


def _read_metadata(session: Any, path: Path) -> dict[str, Any]:
    """The graph's ``anomalynav`` JSON, checked for its format."""
    raw = session.get_modelmeta().custom_metadata_map.get(ONNX_META_KEY)
    if raw is None:
        raise InputError("ONNX model has no anomalynav metadata (not written by "
                         "anomalynav export-model)", path)
    try:
        meta = json.loads(raw)
    except json.JSONDecodeError as exc:
        raise InputError(f"anomalynav metadata is not valid JSON ({exc.msg})", path) from None
    if not isinstance(meta, dict):
        raise InputError(f"anomalynav metadata is a JSON {type(meta).__name__}, not an "
                         f"object", path)
    if meta.get("format") != ONNX_FORMAT:
        raise InputError(f"anomalynav metadata has format {meta.get('format')!r}, "
                         f"expected {ONNX_FORMAT!r}", path)
    if meta.get("format_version") != ONNX_FORMAT_VERSION:
        raise InputError(f"ONNX model format version {meta.get('format_version')!r} is not "
                         f"supported (this anomalynav reads {ONNX_FORMAT_VERSION})", path)
    return meta


class OnnxDetector:
    """A fitted detector from an exported ONNX graph; ``OnnxDetector.load(path)``.

    Attributes (as ``Detector``): ``method``, ``modalities``, ``method_``, ``modalities_``,
    ``preprocessing_``, ``threshold_``, ``threshold_info_``, ``train_summary_``; and
    ``path_``, ``threads_``, ``description_`` (model.json's description at export).
    """

    def __init__(self, session: Any, meta: dict[str, Any], path: Path, threads: int) -> None:
        model = meta["model"]
        self.session_, self.path_, self.threads_ = session, path, threads
        self.method_: Method = method_spec(model["method"])
        self.modalities_: ModalitySet = ModalitySet.parse(model["modalities"])
        #: The names, as ``Detector``'s hyperparameters of the same name.
        self.method, self.modalities = self.method_.name, str(self.modalities_)
        self.preprocessing_ = checked_preprocessing(model["preprocessing"], self.modalities_)
        self.threshold_, self.threshold_info_ = checked_threshold(model["threshold"])
        self.train_summary_: dict[str, Any] = checked_training_data(
            model.get("training_data", {}))
        self.description_: dict[str, Any] = model
        self._input, self._output = meta["input"]["name"], meta["output"]["name"]
        geometry = {"patch": PATCH, "stride": STRIDE, "centre_offset": CENTRE_OFFSET}
        cells = dict(meta.get("cells") or {})
        #: Every how many cells the graph scores (``export-model --cell-step``; files
        #: written before the option have none: 1).
        self.cell_step_: int = checked_cell_step(cells.pop("cell_step", 1))
        if cells != geometry:
            raise InputError(f"cell geometry {meta.get('cells')!r} is not this anomalynav's "
                             f"{geometry}")
        inputs, outputs = session.get_inputs(), session.get_outputs()
        if [i.name for i in inputs] != [self._input] or self._output not in [
                o.name for o in outputs]:
            raise InputError(f"graph inputs {[i.name for i in inputs]} / outputs "
                             f"{[o.name for o in outputs]} are not the metadata's "
                             f"{self._input!r} / {self._output!r}")
        channels = inputs[0].shape[1]
        if len(inputs[0].shape) != 4 or channels != self.modalities_.n_channels:
            raise InputError(f"graph input has shape {inputs[0].shape}, modalities "
                             f"{self.modalities_} need (1, {self.modalities_.n_channels}, "
                             f"H, W)")

    @classmethod
    def load(cls, path: str | Path, threads: int | None = None) -> OnnxDetector:
        """Open ``path`` on ONNX Runtime's CPU provider with ``threads`` intra-op threads
        (default: ``cores.current_threads()``, what ``--threads`` set, else one per usable
        core); InputError naming it if unusable."""
        ort = onnx_runtime()
        path = check_onnx_file(path)
        if threads is None:
            threads = current_threads()
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.log_severity_level = 4  # errors become our one line, not its log
        try:
            session = ort.InferenceSession(str(path), options,
                                           providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own untyped errors
            raise InputError(f"not a loadable ONNX model ({str(exc).splitlines()[0]})",
                             path) from None
        meta = _read_metadata(session, path)
        try:
            det = cls(session, meta, path, threads)
        except InputError as exc:
            raise InputError(f"bad anomalynav metadata ({exc.problem})", path) from None
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"bad anomalynav metadata ({type(exc).__name__}: {exc})",
                             path) from None
        probe = det.score_cells(np.zeros((1, det.modalities_.n_channels, PATCH, PATCH),
                                         np.float32))
        if np.isnan(probe).any() or np.isposinf(probe).any():
            raise InputError("the graph scores a blank patch as NaN or infinity (damaged "
                             "weights?)", path)
        return det

    def __repr__(self) -> str:
        return f"OnnxDetector({self.method_.name}, {self.modalities_}, {self.path_})"

    def score_cells(self, x: np.ndarray) -> np.ndarray:
        """The graph itself: (1, C, H, W) float32 stack -> (h, w) float32 cell scores
        (unchecked; ``score_image`` checks and places them on pixels)."""
        try:
            return self.session_.run([self._output], {self._input: x})[0][0]
        except Exception as exc:  # onnxruntime raises its own untyped errors
            reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise InputError(f"ONNX Runtime could not score a {x.shape} input "
                             f"({reason[:160]})", self.path_) from None

    def score(self, x: PatchSet | np.ndarray) -> np.ndarray:
        """Anomaly scores, higher = more anomalous: (N, C, 32, 32) or PatchSet -> (N,) float64."""
        arr = checked_patches(x, self.modalities_)
        out = [self.score_cells(np.ascontiguousarray(p[None]))[0, 0] for p in arr]
        return finite_scores(np.asarray(out, dtype=np.float64))

    def predict(self, x: PatchSet | np.ndarray) -> np.ndarray:
        """(N,) bool: True = anomalous (score above ``threshold_``)."""
        return self.score(x) > self.threshold_

    def score_image(self, stack: np.ndarray, valid: np.ndarray | None = None, *,
                    cell_step: int = 1) -> np.ndarray:
        """(H, W) float32 per-pixel anomaly map of a (C, H, W) stack, NaN = unknown, as
        ``Detector.score_image``. The graph scores every ``cell_step_``-th cell, as it was
        exported (``export-model --cell-step``): ``cell_step`` is checked and otherwise
        ignored (a graph of step 1 gives the exact map, so ``navigate``'s step-2 scoring
        costs the full frame with it)."""
        arr = checked_stack(stack, self.modalities_, valid, cell_step)
        return frame_scores(self.score_cells(np.ascontiguousarray(arr[None])), arr.shape[1:], valid)

    def frame_input(self, rgb: np.ndarray | None, depth: np.ndarray | None,
                    K: np.ndarray | None, R_world_camera: np.ndarray | None
                    ) -> tuple[np.ndarray, np.ndarray]:
        """(C, H, W) float32 stack and (H, W) validity of a raw frame, by the recorded
        pre-processing (``Preprocessing.frame_input``)."""
        return self.preprocessing_.frame_input(rgb, depth, K, R_world_camera)


def load_model(path: str | Path, device: str | None = None) -> ScoringModel:
    """A fitted model: an exported ``.onnx`` file on ONNX Runtime (CPU, no torch), or a run
    folder as a torch ``Detector`` on ``device`` (default: the one it records).

    Both answer ``score``, ``score_image``, ``frame_input`` and ``threshold_`` alike.
    """
    path = Path(path)
    if path.suffix == ONNX_SUFFIX:
        if device not in (None, "auto", "cpu"):
            raise InputError(f"an ONNX model scores on the CPU (ONNX Runtime), not on "
                             f"{device!r}; drop --device", path)
        return OnnxDetector.load(path)
    from anomalynav.models.detector import Detector

    return Detector.load(path, device=device)
