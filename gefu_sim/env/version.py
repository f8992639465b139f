"""The simulator's version: bumped whenever what it outputs changes (physics, roads, expert,
sensors). A recording made before is re-recorded by the pipeline, and closed-loop episodes
stored before are driven again (gefu_sim.evaluation.store.settings_fingerprint).

2 = issue 14's realism fixes (blur, DVS bandwidth, tunnel shading, expert, seeding and timing);
3 = study v2's winding country roads (clothoid transitions, speed-scaled radii, short straights).
"""

SIMULATOR_VERSION = 3
