"""Sensors: range-profile sensor models and range profiles (paper A), the rectified stereo
camera (paper B).
"""

from ._models import (
    AbstractSensorModel as AbstractSensorModel,
    LaserSensor as LaserSensor,
    OmniStereoSensor as OmniStereoSensor,
    paper_a_omnistereo as paper_a_omnistereo,
)
from ._range_profile import RangeProfile as RangeProfile
from ._stereo_camera import (
    StereoCamera as StereoCamera,
    bumblebee as bumblebee,
)
