"""Simulators: stereo scenes for paper B (2D worlds come with paper A)."""
