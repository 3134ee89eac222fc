"""Paper A's Kalman filter over a window of the last k scans, and whole ego-motion runs."""

from ._egomotion import (
    ACTIONS as ACTIONS,
    EgoMotionSolution as EgoMotionSolution,
    plan_egomotion_lattice as plan_egomotion_lattice,
    run_egomotion as run_egomotion,
)
from ._local_map_odometry import (
    CORRIDOR_ANISOTROPY as CORRIDOR_ANISOTROPY,
    INFORMATION_MARGIN as INFORMATION_MARGIN,
    LocalMapStep as LocalMapStep,
    corridor_axis as corridor_axis,
    fuse_degenerate as fuse_degenerate,
    local_map_step as local_map_step,
)
from ._methods import (
    AbstractEgoMotionMethod as AbstractEgoMotionMethod,
    LocalMap as LocalMap,
    WindowFilter as WindowFilter,
    WithoutKalman as WithoutKalman,
    WithoutUncertainty as WithoutUncertainty,
    egomotion_method as egomotion_method,
)
from ._settings import FilterSettings as FilterSettings
from ._window_filter import (
    InnovationConsistency as InnovationConsistency,
    WindowFilterSolution as WindowFilterSolution,
    WindowState as WindowState,
    WindowStep as WindowStep,
    init_window as init_window,
    innovation_consistency as innovation_consistency,
    window_filter as window_filter,
    window_step as window_step,
)
