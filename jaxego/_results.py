"""Result codes shared by every jaxego kernel (optimistix style)."""

import optimistix as optx


class RESULTS(optx.RESULTS):
    """Outcome of a jaxego solve; `RESULTS.successful` when nothing went wrong.

    Inherits optimistix's codes (`successful`, `max_steps_reached`, `nonlinear_divergence`, …)
    and adds one message per degenerate case that jaxego detects inside `jit`. A result that
    is not `successful` always comes with finite fallback values (never NaN).
    """

    too_few_points = "Fewer than three valid (unmasked, finite) point correspondences."
    degenerate_points = (
        "The valid points are coincident or collinear: the rotation about their line is "
        "unobservable."
    )
    nonfinite_data = "A valid (unmasked) point, pixel or covariance contains NaN or inf."
    invalid_covariance = (
        "A point covariance is not symmetric positive definite (or the pixel variance is not "
        "positive)."
    )
    singular_normal_matrix = "The normal (information) matrix of the solve is singular."
    invalid_pixels = "A pixel triple has non-positive disparity (u_left - u_right <= 0)."
    too_few_bearings = (
        "A range profile has fewer valid bearings than `min_common_bearings` (empty or "
        "all-missing profile)."
    )
    no_valid_candidate = (
        "No lattice candidate has `min_common_bearings` bearings in common with the predicted "
        "view."
    )
    invalid_prior = "The prior pose or covariance is not finite, not symmetric or not PSD."
    invalid_measurement = "A valid range-profile reading is not finite or not positive."
    not_matched = (
        "The match was not computed: the run's `match_lags` leave this scan of the window out."
    )
    invalid_parameters = (
        "A matcher parameter is outside its domain (κ and the covariance scale finite and > 0, "
        "the χ² level in (0, 1), the clip softness, max_gap and gap_ratio finite and >= 0; see "
        "`scan_matching.TRACED_DOMAINS`)."
    )
    invalid_sensor = "A sensor-model parameter (σ, baseline, focal length) is not finite and > 0."
    lattice_edge = (
        "The truth may lie outside the lattice: the response peaks on its rim, with more than "
        "`MatchParameters.max_edge_mass` of it there, and the refined estimate lies beyond the "
        "outermost cells or the profiles disagree there (re-match on a wider or re-centred "
        "one)."
    )
    poor_agreement = (
        "Fewer than `MatchParameters.min_inlier_fraction` of the common bearings agree within "
        "the χ² clip at the estimate: the profiles do not match there."
    )
    numerical_overflow = (
        "The estimate left the floating-point range: inputs too large for the dtype."
    )
    search_unresolved = (
        "The coarse-to-fine lattice search could not confine the response to its budget of "
        "fine cells (`CoarseToFine.max_blocks`, `tolerance`); with `fallback='flag'` the match "
        "carries the prior."
    )


#: the name of every result code, by its integer index (`result_index`)
RESULT_NAMES: tuple[str, ...] = tuple(
    name for name, _ in sorted(RESULTS._name_to_item.items(), key=lambda kv: kv[1]._value)
)


def result_index(result: RESULTS):
    """The integer index of a result (or an array of them, under `vmap`): what studies count
    and what `RESULT_NAMES` names."""
    return result._value


def result_name(index) -> str:
    """The name of a result code's integer index (e.g. `"lattice_edge"`)."""
    return RESULT_NAMES[int(index)]
