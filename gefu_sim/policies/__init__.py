"""Policies: what `--policy NAME` means (specs in policies/*.toml) and their one interface."""
