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
    trained on its cached features.
    """

    name: str
    title: str
    head: Head
    pretrain: bool
    frozen: bool = False
    soft: bool = False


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
    Method("gauss", "Gaussian on patch mean and std (baseline)", "gauss", pretrain=False),
)}
#: The paper's eight methods (Table I), in its column order.
PAPER_METHODS: tuple[str, ...] = tuple(m for m in METHODS if m != "gauss")

#: Device specs: ``auto`` (CUDA when available), ``cpu``, ``cuda``, ``cuda:N`` or ``mps``.
_DEVICE = re.compile(r"auto|cpu|cuda(:[0-9]+)?|mps")


def method_spec(name: str) -> Method:
    """The ``METHODS`` entry called ``name``; InputError naming the choices if unknown."""
    if name not in METHODS:
        raise InputError(f"unknown method {name!r}; choose from {', '.join(METHODS)}")
    return METHODS[name]


def parse_device(spec: object) -> str:
    """Check a device spec (``auto``, ``cpu``, ``cuda``, ``cuda:N``, ``mps``) and return it.

    A torch.device is accepted through its string form. Raises InputError for anything
    else (``gpu``, ``cuda:x``); ``auto`` is resolved by ``Detector``, which has torch.
    """
    text = str(spec)
    if _DEVICE.fullmatch(text) is None:
        raise InputError(f"unknown device {text!r} (use auto, cpu, cuda, cuda:N or mps)")
    return text


__all__ = ["HEADS", "METHODS", "PAPER_METHODS", "Head", "Method", "method_spec", "parse_device"]
