"""Sweep definitions (one sweep per .toml), installed as gefu_sim.specs_sweeps."""
