"""Checks of a saved model's description that need no network (shared by the torch
``Detector.load`` and the torch-free ONNX runtime)."""

from __future__ import annotations

from typing import Any

from anomalynav.errors import InputError
from anomalynav.jsonfile import finite_number

__all__ = ["checked_threshold"]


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
