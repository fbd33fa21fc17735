"""Checks of a saved model's description that need no network (shared by the torch
``Detector.load`` and the torch-free ONNX runtime)."""

from __future__ import annotations

from typing import Any

from anomalynav.data.modalities import ModalitySet, Preprocessing
from anomalynav.errors import InputError
from anomalynav.jsonfile import finite_number

__all__ = ["checked_preprocessing", "checked_threshold", "checked_training_data"]


def checked_threshold(threshold: Any) -> tuple[float, dict[str, Any]]:
    """(threshold value, the rest of the record); the value and its quantiles are finite."""
    if not isinstance(threshold, dict):
        raise InputError("'threshold' must be a JSON object")
    info = dict(threshold)
    value = finite_number(info.pop("value", None), "threshold.value")
    quantiles = info.get("score_quantiles", {})
    if not isinstance(quantiles, dict):
        raise InputError("threshold.score_quantiles must be a JSON object")
    for key, q in quantiles.items():
        finite_number(q, f"threshold.score_quantiles.{key}")
    if "q50" in quantiles and "q95" in quantiles and quantiles["q95"] < quantiles["q50"]:
        raise InputError("threshold.score_quantiles: q95 is below q50")
    return value, info


def checked_training_data(record: Any) -> dict[str, Any]:
    """``training_data`` (a JSON object, may be empty) whose training depths
    (``centre_depth_m``: quantiles in metres, ``q99`` the map's default range) are
    positive finite numbers."""
    if not isinstance(record, dict):
        raise InputError("'training_data' must be a JSON object")
    depths = record.get("centre_depth_m", {})
    if not isinstance(depths, dict):
        raise InputError("training_data.centre_depth_m must be a JSON object")
    for key, q in depths.items():
        if not finite_number(q, f"training_data.centre_depth_m.{key}") > 0:
            raise InputError(f"training_data.centre_depth_m.{key} must be a positive "
                             f"depth in metres, got {q!r}")
    return dict(record)


def checked_preprocessing(record: Any, modalities: ModalitySet) -> Preprocessing:
    """The recorded ``preprocessing`` (``Preprocessing.from_dict``), whose modalities must
    be the model's: an edit of one without the other is refused, not misread."""
    preprocessing = Preprocessing.from_dict(record)
    if preprocessing.modalities != modalities:
        raise InputError(f"preprocessing.modalities {preprocessing.modalities} differ from "
                         f"modalities {modalities}")
    return preprocessing
