"""Policy specs (what `--policy NAME` means), installed as gefu_sim.specs_policies."""
