"""jaxego: differentiable, uncertainty-aware ego-motion estimation in JAX."""

import importlib.metadata

from . import geometry as geometry, registration as registration, sensors as sensors, sim as sim
from ._results import RESULTS as RESULTS
from .registration import (
    RegistrationSolution as RegistrationSolution,
    register as register,
    register_pixels as register_pixels,
    registration_crlb as registration_crlb,
)
from .sensors import StereoCamera as StereoCamera

try:
    __version__ = importlib.metadata.version("jaxego")
except importlib.metadata.PackageNotFoundError:  # running from a source tree
    __version__ = "0.0.0+unknown"
