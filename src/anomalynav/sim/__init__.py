"""Simulated sorties: a procedural outdoor world seen by a legged robot's RGB-D camera.

``simulate_sortie`` writes a sortie folder (see ``anomalynav.data.sortie``) for the
``SimSettings`` it is given: a world (``base``, ``site`` or ``valsite``) under one of five
conditions (sun, twilight, rain, wet, fire); ``contact_sheet`` draws a few of its frames for a
person to look at. ``anomalynav.sim.validation.build_validation_set`` generates a hard
validation set (training patches of ``base``, test patches of ``valsite``).
"""

from anomalynav.sim.sheet import contact_sheet
from anomalynav.sim.simulate import SimSettings, simulate_sortie

__all__ = ["SimSettings", "contact_sheet", "simulate_sortie"]
