"""Readers and writers: CARMEN laser logs, Kümmerle relations, TUM/KITTI/EuRoC trajectories."""

from ._carmen import (
    CarmenLog as CarmenLog,
    flaser_bearings as flaser_bearings,
    read_carmen as read_carmen,
)
from ._relations import Relations as Relations, read_relations as read_relations
from ._text import ParseError as ParseError, open_text as open_text
from ._trajectory_files import (
    read_euroc_groundtruth as read_euroc_groundtruth,
    read_kitti as read_kitti,
    read_tum as read_tum,
    write_kitti as write_kitti,
    write_tum as write_tum,
)
