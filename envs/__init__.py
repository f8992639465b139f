"""Scenario specs (one closed-loop condition per .toml), installed as gefu_sim.specs_envs."""
