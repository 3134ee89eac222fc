"""Registration of corresponding 3D points and of stereo pixels (paper B)."""

from ._crlb import registration_crlb as registration_crlb
from ._objectives import (
    AbstractRegistrationObjective as AbstractRegistrationObjective,
    Euclidean as Euclidean,
    Mahalanobis as Mahalanobis,
    MaximumLikelihood as MaximumLikelihood,
)
from ._pixels import register_pixels as register_pixels
from ._register import register as register
from ._solution import RegistrationSolution as RegistrationSolution
from ._solvers import (
    AbstractRegistrationSolver as AbstractRegistrationSolver,
    ClosedForm as ClosedForm,
    Joint as Joint,
    Newton as Newton,
    PaperGaussNewton as PaperGaussNewton,
)
