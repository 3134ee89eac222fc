"""Pipelines on real data: laser-log odometry (paper A)."""

from ._laser_odometry import (
    LASER_SIGMA_MM as LASER_SIGMA_MM,
    LaserOdometryResult as LaserOdometryResult,
    OdometryNoise as OdometryNoise,
    calibrate_odometry_noise as calibrate_odometry_noise,
    laser_match_parameters as laser_match_parameters,
    laser_odometry as laser_odometry,
    plan_laser_lattice as plan_laser_lattice,
    write_trajectory_png as write_trajectory_png,
)
