"""Matplotlib figures for the papers' plots (needs the `plot` extra; not imported by `jaxego`)."""

from ._egomotion import plot_corridor_experiment as plot_corridor_experiment
from ._registration import plot_registration_study as plot_registration_study
from ._scan_matching import (
    plot_nees_study as plot_nees_study,
    plot_scan_match as plot_scan_match,
)
from ._stereo import (
    plot_lab_case as plot_lab_case,
    plot_stereo_trajectories as plot_stereo_trajectories,
)
