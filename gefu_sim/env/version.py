"""The simulator's version: bumped whenever what it outputs changes (physics, roads, expert,
sensors). A recording made before is re-recorded by the pipeline, and closed-loop episodes
stored before are driven again (gefu_sim.evaluation.store.settings_fingerprint).

2 = issue 14's realism fixes (blur, DVS bandwidth, tunnel shading, expert, seeding and timing);
3 = study v2's winding country roads (clothoid transitions, speed-scaled radii, short straights);
4 = a re-centred car's sensors restart on the new view (no teleport events in a recording either)
and after a collision its pending impact is cleared and the car hit is taken off the road (one
crash, one re-centring).
"""

SIMULATOR_VERSION = 4
