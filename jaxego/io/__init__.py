"""Readers and writers: CARMEN laser logs, Kümmerle relations, TUM/KITTI/EuRoC trajectories,
stereo image folders (EuRoC/ASL, rectified pairs)."""

from ._carmen import (
    CarmenLog as CarmenLog,
    LogReport as LogReport,
    increments as increments,
    read_carmen as read_carmen,
)
from ._carmen_lines import LASER_MESSAGES as LASER_MESSAGES, flaser_bearings as flaser_bearings
from ._carmen_write import write_carmen as write_carmen
from ._relations import Relations as Relations, read_relations as read_relations
from ._stereo_folders import (
    StereoSequence as StereoSequence,
    read_euroc_stereo as read_euroc_stereo,
    read_rectified_pairs as read_rectified_pairs,
    read_stereo_calibration as read_stereo_calibration,
    read_stereo_sequence as read_stereo_sequence,
    write_rectified_pairs as write_rectified_pairs,
)
from ._text import ParseError as ParseError, open_text as open_text
from ._trajectory_files import (
    read_euroc_groundtruth as read_euroc_groundtruth,
    read_kitti as read_kitti,
    read_tum as read_tum,
    write_kitti as write_kitti,
    write_tum as write_tum,
)
