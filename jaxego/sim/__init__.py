"""Simulators: stereo scenes for paper B (2D worlds come with paper A)."""

from ._stereo_scene import (
    StereoPairSample as StereoPairSample,
    sample_points_in_view as sample_points_in_view,
    simulate_stereo_pair as simulate_stereo_pair,
)
