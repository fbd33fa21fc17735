"""The paper's study: Table I grid, incremental study, inference timing; resumable.

Functions the CLI calls (each command is one call)::

    run_table(TableSettings(data_root=..., train=(...), pos=..., neg=..., out=STUDY)) -> STUDY
    render_report(STUDY, fmt="md" | "latex" | "html", out=None) -> str
    run_incremental(IncrementalSettings(data_root=..., base=..., add=(...),
                                        test={COND: (POS, NEG)}, out=STUDY)) -> STUDY
    run_timing(methods=..., modalities="RGB+G+N", size=(848, 480), device="auto")

See docs/study.md.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "run_table": "anomalynav.experiments.study",
    "TableSettings": "anomalynav.experiments.settings",
    "IncrementalSettings": "anomalynav.experiments.settings",
    "StudySettings": "anomalynav.experiments.settings",
    "BackendSettings": "anomalynav.experiments.settings",
    "TrainConfig": "anomalynav.experiments.runner",
    "render_report": "anomalynav.experiments.table",
    "run_incremental": "anomalynav.experiments.incremental",
    "parse_test_specs": "anomalynav.experiments.incremental",
    "run_timing": "anomalynav.experiments.timing",
    "TABLE1_MODALITIES": "anomalynav.experiments.grid",
    "METHOD_ORDER": "anomalynav.experiments.grid",
}

__all__ = list(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'anomalynav.experiments' has no attribute {name!r}")
