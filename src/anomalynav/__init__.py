"""anomalynav: learn safe terrain from a legged robot's footsteps; flag the rest as anomalous.

Public API (imported lazily so that the CLI starts fast)::

    from anomalynav import Detector, PatchSet, load_anna, ModalitySet, read_sortie
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_EXPORTS = {
    "Detector": "anomalynav.models.detector",
    "PatchSet": "anomalynav.data.patchset",
    "load_anna": "anomalynav.data.anna",
    "write_anna": "anomalynav.data.anna",
    "ModalitySet": "anomalynav.data.modalities",
    "Preprocessing": "anomalynav.data.modalities",
    "Sortie": "anomalynav.data.sortie",
    "read_sortie": "anomalynav.data.sortie",
    "TraversabilityMap": "anomalynav.data.grid",
    "METHODS": "anomalynav.models.methods",
    "InputError": "anomalynav.errors",
    "evaluate_scores": "anomalynav.metrics",
}

__all__ = ["__version__", *_EXPORTS]


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'anomalynav' has no attribute {name!r}")
