"""Rendering linear irradiance: the dashcam (pinhole over highway-env road geometry) and the top-down view."""
