"""Pipelines on real data: laser-log odometry (paper A), stereo image odometry (paper B)."""

from ..calibration._laser_log import scan_poses as scan_poses
from ._laser_odometry import (
    Checkpoint as Checkpoint,
    LaserOdometrySolution as LaserOdometrySolution,
    laser_odometry as laser_odometry,
    plan_laser_lattice as plan_laser_lattice,
    trajectory_figure as trajectory_figure,
    window_match_lags as window_match_lags,
)
from ._stereo_odometry import (
    Drift as Drift,
    StereoRun as StereoRun,
    end_to_end_drift as end_to_end_drift,
    run_stereo_sequence as run_stereo_sequence,
    sequence_features as sequence_features,
    to_body_frame as to_body_frame,
)
