"""The study grid: which runs exist, in which order, and the seed of each.

A *run* is one training of one method on one modality set plus its evaluation; Table I is
8 methods x 13 modality sets x N runs. Seeds are derived from (study seed, method,
modalities, run index) by a hash, so that they do not depend on the order in which runs are
executed, on the backend, or on which other cells are in the grid: adding a method or more
runs to a study never changes the seed (and therefore the AUROC) of an existing run.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass

from anomalynav.data.modalities import ModalitySet
from anomalynav.errors import InputError
from anomalynav.models.methods import METHODS, PAPER_METHODS

#: The paper's Table I rows, in its order.
TABLE1_MODALITIES: tuple[str, ...] = (
    "RGB", "D", "RGB+D", "RGB+G", "RGB+N", "RGB+A", "D+N", "D+A", "G+A",
    "RGB+D+N", "RGB+D+A", "RGB+G+N", "RGB+G+A")
#: The paper's Table I columns, in its order, then the gauss baseline (not in the paper).
METHOD_ORDER: tuple[str, ...] = tuple(METHODS)
#: Column headers as the paper writes them.
METHOD_TITLES: dict[str, str] = {
    "ae": "Autoencoder", "svdd-soft": "SVDD Soft, no pretr.", "svdd-hard": "SVDD Hard, no pretr.",
    "svdd-soft-pre": "SVDD Soft, pretr.", "svdd-hard-pre": "SVDD Hard, pretr.",
    "nvp": "NVP, no pretr.", "nvp-pre": "NVP, pretr.", "nvp-fixed": "NVP, fixed features",
    "gauss": "Gauss baseline", "ae-gauss": "AE x Gauss"}


def parse_methods(methods: str | Sequence[str]) -> tuple[str, ...]:
    """``"all"`` (the paper's eight and the gauss baseline), ``"paper"`` (the eight) or a
    list / comma-separated string of method names -> canonical tuple.

    The result keeps the paper's column order whatever order the user gave.
    """
    if isinstance(methods, str):
        methods = [m for m in methods.split(",") if m.strip()]
    names = [m.strip() for m in methods]
    if names == ["all"]:
        return METHOD_ORDER
    if names == ["paper"]:
        return PAPER_METHODS
    unknown = [m for m in names if m not in METHODS]
    if unknown or not names:
        raise InputError(f"unknown method {', '.join(unknown) or '(none given)'}; choose "
                         f"'all', 'paper' or from {', '.join(METHOD_ORDER)}")
    if len(set(names)) != len(names):
        raise InputError(f"method listed twice in {','.join(names)}")
    return tuple(m for m in METHOD_ORDER if m in names)


def parse_modality_sets(modalities: str | Sequence[str]) -> tuple[str, ...]:
    """``"table1"`` or a list / comma-separated string of sets (``RGB+G+N``) -> canonical.

    Each set is written in canonical channel order (``N+RGB`` -> ``RGB+N``); the sets keep the
    given order (``table1``: the paper's row order).
    """
    if isinstance(modalities, str):
        modalities = [m for m in modalities.split(",") if m.strip()]
    items = [m.strip() for m in modalities]
    if [m.lower() for m in items] == ["table1"]:
        return TABLE1_MODALITIES
    if not items:
        raise InputError("no modality set given (use 'table1' or e.g. RGB,D,RGB+G+N)")
    sets = [str(ModalitySet.parse(m)) for m in items]
    if len(set(sets)) != len(sets):
        raise InputError(f"modality set listed twice in {','.join(items)}")
    return tuple(sets)


def derive_seed(seed: int, method: str, modalities: str, run: int, variant: str = "") -> int:
    """Seed of one run: a hash of (study seed, method, modalities, run, variant) in [0, 2^31).

    Independent of the execution order and the backend, so the local and Ray backends, and
    a resumed study, train every run with the same seed.
    """
    key = f"anomalynav-study|{int(seed)}|{method}|{modalities}|{int(run)}|{variant}"
    return int.from_bytes(hashlib.sha256(key.encode("utf-8")).digest()[:4], "big") >> 1


@dataclass(frozen=True)
class RunKey:
    """Identity of one run in a study; unique in the results database.

    ``variant`` distinguishes runs of one method/modalities that differ in something else:
    the training set of an incremental-study step (``""`` for Table I).
    """

    study: str
    variant: str
    method: str
    modalities: str
    run: int

    def label(self) -> str:
        """Short human-readable name, e.g. ``nvp-fixed RGB+G+N #0``."""
        extra = f" [{self.variant}]" if self.variant else ""
        return f"{self.method} {self.modalities}{extra} #{self.run}"


def table_grid(methods: Sequence[str], modalities: Sequence[str], runs: int,
               study: str = "table1") -> list[RunKey]:
    """All runs of a Table I style grid, run index outermost.

    Run 0 of every cell comes first, then run 1 of every cell, ...: a grid that is stopped
    early (or given too little time) still has a complete table with fewer runs per cell.
    Within one run index the order is the paper's: rows (modality sets), then columns.
    """
    if runs < 1:
        raise InputError(f"runs must be at least 1, got {runs}")
    return [RunKey(study, "", m, ms, r) for r in range(runs) for ms in modalities
            for m in methods]


__all__ = ["METHOD_ORDER", "METHOD_TITLES", "TABLE1_MODALITIES", "RunKey", "derive_seed",
           "parse_methods", "parse_modality_sets", "table_grid"]
