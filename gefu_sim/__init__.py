"""gefu-sim: closed-loop evaluation of GEFU event-camera steering models on highway-env."""

import os

__version__ = "0.1.0"

# Headless by default. SDL's "dummy" driver makes highway-env's viewer draw nothing
# (black frames), "offscreen" renders for real; never set dummy here.
os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

from gefu_sim.env.registration import register_envs  # noqa: E402

register_envs()
