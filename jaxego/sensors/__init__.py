"""Sensors: the rectified stereo camera (range-profile sensors come with paper A)."""

from ._stereo_camera import (
    BUMBLEBEE_RANGE_MM as BUMBLEBEE_RANGE_MM,
    UNKNOWN_POINT_VARIANCE as UNKNOWN_POINT_VARIANCE,
    StereoCamera as StereoCamera,
    bumblebee as bumblebee,
)
