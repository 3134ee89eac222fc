"""jaxego: differentiable, uncertainty-aware ego-motion estimation in JAX."""

import importlib.metadata as _metadata

from . import (
    calibration as calibration,
    data as data,
    filtering as filtering,
    geometry as geometry,
    io as io,
    pipelines as pipelines,
    registration as registration,
    scan_matching as scan_matching,
    sensors as sensors,
    sim as sim,
    trajectory as trajectory,
)
from ._results import RESULTS as RESULTS, result_index as result_index, result_name as result_name
from .filtering import (
    EgoMotionSolution as EgoMotionSolution,
    FilterSettings as FilterSettings,
    LocalMap as LocalMap,
    WindowFilter as WindowFilter,
    WithoutKalman as WithoutKalman,
    WithoutUncertainty as WithoutUncertainty,
    run_egomotion as run_egomotion,
    window_filter as window_filter,
)
from .registration import (
    RegistrationSolution as RegistrationSolution,
    register as register,
    register_pixels as register_pixels,
    registration_crlb as registration_crlb,
)
from .scan_matching import (
    CoarseToFine as CoarseToFine,
    Exhaustive as Exhaustive,
    LatticeShape as LatticeShape,
    MatchParameters as MatchParameters,
    MatchSolution as MatchSolution,
    match_without_kalman_filter as match_without_kalman_filter,
    match_without_uncertainty as match_without_uncertainty,
    plan_lattice as plan_lattice,
    scan_match as scan_match,
)
from .sensors import (
    LaserSensor as LaserSensor,
    OmniStereoSensor as OmniStereoSensor,
    RangeProfile as RangeProfile,
    StereoCamera as StereoCamera,
)

try:
    __version__ = _metadata.version("jaxego")
except _metadata.PackageNotFoundError:  # running from a source tree
    __version__ = "0.0.0+unknown"
