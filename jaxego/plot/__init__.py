"""Matplotlib figures for the papers' plots (needs the `plot` extra; not imported by `jaxego`)."""

from ._registration import plot_registration_study as plot_registration_study
