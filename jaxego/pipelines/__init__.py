"""Pipelines on real data: laser-log odometry (paper A), stereo image odometry (paper B)."""

from ._laser_odometry import (
    LASER_SIGMA_MM as LASER_SIGMA_MM,
    ROBUST_PILOT_SCANS as ROBUST_PILOT_SCANS,
    LaserOdometryResult as LaserOdometryResult,
    OdometryNoise as OdometryNoise,
    calibrate_odometry_noise as calibrate_odometry_noise,
    calibrate_robust_update as calibrate_robust_update,
    laser_match_lags as laser_match_lags,
    laser_match_parameters as laser_match_parameters,
    laser_odometry as laser_odometry,
    plan_laser_lattice as plan_laser_lattice,
    write_trajectory_png as write_trajectory_png,
)
from ._stereo_odometry import (
    Drift as Drift,
    StereoRun as StereoRun,
    end_to_end_drift as end_to_end_drift,
    pooled_pixel_variance as pooled_pixel_variance,
    run_stereo_sequence as run_stereo_sequence,
    sequence_features as sequence_features,
    to_body_frame as to_body_frame,
)
