"""Simulators: 2D worlds, range profiles and a differential-drive robot (paper A), stereo
scenes (paper B).
"""

from ._laser_logs import simulate_laser_log as simulate_laser_log
from ._planar_stereo import (
    RenderedFrame as RenderedFrame,
    RenderedSequence as RenderedSequence,
    TexturedPlane as TexturedPlane,
    default_textures as default_textures,
    image_overlap as image_overlap,
    lab_circle_poses as lab_circle_poses,
    lab_room as lab_room,
    render_lab_sequence as render_lab_sequence,
    render_stereo_pair as render_stereo_pair,
    render_view as render_view,
    write_rendered_sequence as write_rendered_sequence,
)
from ._robot import (
    DifferentialDrive as DifferentialDrive,
    Odometry as Odometry,
    arc_increment as arc_increment,
    controls_from_poses as controls_from_poses,
    cord_bump as cord_bump,
    dead_reckoning as dead_reckoning,
    drive as drive,
    odometry_covariance as odometry_covariance,
    simulate_odometry as simulate_odometry,
    straight_controls as straight_controls,
)
from ._runs import RobotRun as RobotRun, simulate_run as simulate_run
from ._scan_pairs import (
    ScanPair as ScanPair,
    ScanScene as ScanScene,
    cluttered_room_scene as cluttered_room_scene,
    corridor_scene as corridor_scene,
    loop_controls as loop_controls,
    room_loop as room_loop,
    simulate_scan_pair as simulate_scan_pair,
)
from ._stereo_scene import (
    StereoPairSample as StereoPairSample,
    sample_points_in_view as sample_points_in_view,
    simulate_stereo_pair as simulate_stereo_pair,
)
from ._world2d import (
    World2D as World2D,
    cluttered_room as cluttered_room,
    corridor as corridor,
    polygon_world as polygon_world,
    raycast as raycast,
    simulate_range_profile as simulate_range_profile,
)
