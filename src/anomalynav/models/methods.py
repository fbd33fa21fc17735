"""The eight methods of the paper's Table I, the trivial baseline and the device names,
without importing torch.

This is the one owner of the method list and of device parsing: ``Detector`` builds and
validates from it, and the CLI checks its options against it before loading torch.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal

from anomalynav.errors import InputError

Head = Literal["ae", "svdd", "nvp", "gauss"]
HEADS: tuple[Head, ...] = ("ae", "svdd", "nvp", "gauss")


@dataclass(frozen=True)
class Method:
    """One column of Table I (or the ``gauss`` baseline): which head, how the encoder is trained.

    ``pretrain``: the encoder is first trained as an autoencoder (for ``ae`` that stage is
    the whole method). ``frozen``: the encoder is frozen after pretraining and the head is
    trained on its cached features. ``fuse_gauss``: the autoencoder's error is fused with
    the gauss baseline's distance (``ae-gauss``). ``paper``: a column of Table I.
    """

    name: str
    title: str
    head: Head
    pretrain: bool
    frozen: bool = False
    soft: bool = False
    fuse_gauss: bool = False
    paper: bool = True


METHODS: dict[str, Method] = {m.name: m for m in (
    Method("ae", "Autoencoder", "ae", pretrain=True),
    Method("svdd-soft", "SVDD Soft, no pretraining", "svdd", pretrain=False, soft=True),
    Method("svdd-hard", "SVDD Hard, no pretraining", "svdd", pretrain=False),
    Method("svdd-soft-pre", "SVDD Soft, pretrained", "svdd", pretrain=True, soft=True),
    Method("svdd-hard-pre", "SVDD Hard, pretrained", "svdd", pretrain=True),
    Method("nvp", "NVP, no pretraining", "nvp", pretrain=False),
    Method("nvp-pre", "NVP, pretrained", "nvp", pretrain=True),
    Method("nvp-fixed", "NVP, fixed features", "nvp", pretrain=True, frozen=True),
    # Not in the paper: the baseline every learned method must beat (models/gauss.py).
    Method("gauss", "Gaussian on patch mean and std (baseline)", "gauss", pretrain=False,
           paper=False),
    # Not in the paper: the default, chosen on the hard validation set (docs/quality.md).
    Method("ae-gauss", "Autoencoder x Gauss baseline", "ae", pretrain=True, fuse_gauss=True,
           paper=False),
)}
#: Heads that can also learn from a few labelled negatives (Deep SAD's term).
NEGATIVE_HEADS: tuple[Head, ...] = ("ae", "svdd")
#: The paper's eight methods (Table I), in its column order.
PAPER_METHODS: tuple[str, ...] = tuple(m for m, spec in METHODS.items() if spec.paper)

#: Training presets (``anomalynav.models.train.PRESETS``) and the default one, chosen on the
#: hard validation set (docs/quality.md): ``robust`` re-exposes RGB and trains briefly.
PRESET_NAMES: tuple[str, ...] = ("robust", "fast", "paper")
DEFAULT_PRESET = "robust"
#: The default method, chosen on the same set (the paper's best, nvp-fixed, one flag away).
DEFAULT_METHOD = "ae-gauss"

#: Device specs: ``auto`` (CUDA when available), ``cpu``, ``cuda``, ``cuda:N`` or ``mps``.
_DEVICE = re.compile(r"auto|cpu|cuda(:[0-9]+)?|mps")


def method_spec(name: str) -> Method:
    """The ``METHODS`` entry called ``name``; InputError naming the choices if unknown."""
    if name not in METHODS:
        raise InputError(f"unknown method {name!r}; choose from {', '.join(METHODS)}")
    return METHODS[name]


def check_negatives(spec: Method) -> None:
    """InputError unless ``spec`` can learn from labelled negatives (``NEGATIVE_HEADS``)."""
    if spec.head not in NEGATIVE_HEADS:
        raise InputError(f"labelled negatives are used by the ae and svdd methods (Deep "
                         f"SAD); {spec.name} is trained on positives only")


def parse_device(spec: object) -> str:
    """Check a device spec (``auto``, ``cpu``, ``cuda``, ``cuda:N``, ``mps``) and return it.

    A torch.device is accepted through its string form. Raises InputError for anything
    else (``gpu``, ``cuda:x``); ``auto`` is resolved by ``Detector``, which has torch.
    """
    text = str(spec)
    if _DEVICE.fullmatch(text) is None:
        raise InputError(f"unknown device {text!r} (use auto, cpu, cuda, cuda:N or mps)")
    return text


__all__ = ["DEFAULT_METHOD", "DEFAULT_PRESET", "HEADS", "METHODS", "NEGATIVE_HEADS",
           "PAPER_METHODS", "PRESET_NAMES", "Head", "Method", "check_negatives", "method_spec",
           "parse_device"]
