"""Dose-response sweeps: one scenario key varied, every policy driven at each value (`gefu-sim sweep`)."""
