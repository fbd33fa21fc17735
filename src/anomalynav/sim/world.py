"""``build_world``: the simulated world of a kind and seed, built once per process.

The kinds are ``site`` (``world_site``: the search-and-rescue ground), ``base``
(``world_base``: park, forest and farmland) and ``valsite`` (``world_valsite``: a hard
rescue ground on materials no other world uses, for validation sets); all stamp a
``canvas.Canvas`` into a ``canvas.World``.
"""

from __future__ import annotations

import functools

from anomalynav.sim.canvas import World
from anomalynav.sim.world_base import build_base
from anomalynav.sim.world_site import build_site
from anomalynav.sim.world_valsite import build_valsite


@functools.lru_cache(maxsize=4)
def build_world(kind: str, seed: int) -> World:
    """The world of a kind (``base``, ``site`` or ``valsite``) and seed (cached per process)."""
    if kind == "site":
        return build_site(seed)
    if kind == "base":
        return build_base(seed)
    if kind == "valsite":
        return build_valsite(seed)
    raise ValueError(f"unknown world {kind!r}")
