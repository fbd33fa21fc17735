"""Simulated sorties: a procedural outdoor world seen by a legged robot's RGB-D camera.

``simulate_sortie`` writes a sortie folder (see ``anomalynav.data.sortie``) for the
``SimSettings`` it is given: a world (``base`` or ``site``) under one of five conditions
(sun, twilight, rain, wet, fire); ``contact_sheet`` draws a few of its frames for a person
to look at.
"""

from anomalynav.sim.sheet import contact_sheet
from anomalynav.sim.simulate import SimSettings, simulate_sortie

__all__ = ["SimSettings", "contact_sheet", "simulate_sortie"]
