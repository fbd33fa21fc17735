"""The demo's sizes and the site conditions it tests on (shared by the demo and its report)."""

from __future__ import annotations

from dataclasses import dataclass

#: Site conditions of the demo's test sorties, in report order (the first is mapped).
CONDITIONS = ("sun", "twilight", "rain", "wet", "fire")


@dataclass(frozen=True)
class DemoConfig:
    """Sizes of the demo; the defaults take about 9 minutes on 2 cores (15 is the budget).

    ``map_frames`` frames are simulated for the sunny site sortie (the one that is mapped),
    so that consecutive views overlap; the other conditions get ``site_frames``.
    """

    base_sorties: int = 3
    base_frames: int = 60
    site_frames: int = 50
    map_frames: int = 150
    test_limit: int = 400
    #: Frames of the walk whose light changes (online learning, 424x240).
    online_frames: int = 120
    seed: int = 0
    #: The default detector first (it maps and navigates), the paper's best, the baseline.
    models: tuple[tuple[str, str], ...] = (("ae-gauss", "RGB+G+N"), ("nvp-fixed", "RGB+G+N"),
                                           ("gauss", "RGB+G+N"))


__all__ = ["CONDITIONS", "DemoConfig"]
