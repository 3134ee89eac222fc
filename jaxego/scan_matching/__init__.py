"""Range-profile scan matching with uncertainty (paper A §III)."""

from ._baselines import (
    match_without_kalman_filter as match_without_kalman_filter,
    match_without_uncertainty as match_without_uncertainty,
)
from ._evaluate import LatticeDiff as LatticeDiff
from ._information import surface_information as surface_information
from ._lattice import (
    Lattice as Lattice,
    LatticeShape as LatticeShape,
    lattice_positions as lattice_positions,
    plan_lattice as plan_lattice,
)
from ._local_map import fused_reference as fused_reference
from ._match import (
    MatchSolution as MatchSolution,
    agreement as agreement,
    match_response as match_response,
    scan_match as scan_match,
    scan_match_diff as scan_match_diff,
)
from ._parameters import (
    TRACED_DOMAINS as TRACED_DOMAINS,
    MatchParameters as MatchParameters,
    sanitize_parameters as sanitize_parameters,
)
from ._predicted_view import PredictedView as PredictedView, predicted_view as predicted_view
from ._response import (
    chi2_threshold as chi2_threshold,
    clip_difference as clip_difference,
    response_moments as response_moments,
    response_weights as response_weights,
)
from ._search import CoarseToFine as CoarseToFine, Exhaustive as Exhaustive
from ._symmetric import symmetric_scan_match as symmetric_scan_match
