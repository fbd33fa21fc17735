"""Closed-loop navigation in the simulator: walk to a goal, mapping and replanning as you go."""
