"""Calibration and tuning on the user's own data: every `tune_*`, `calibrate_*` and `fit_*`.

- `tune_matcher` — the matcher's κ, χ² level (and the sensor's σ) by BFGS on the negative
  log-likelihood of known motions (`matcher_nll`) over the user's scan pairs.
- `calibrate_log` — a laser log's odometry source, laser σ, laser mount and odometry noise
  from its own scan matches (`fit_odometry_noise`, `fit_mount`).
- `fit_match_covariance_scales` — per-lag factors on the window filter's match covariances
  by the marginal likelihood of its innovations (no ground truth).
- `fit_innovation_t` — a Student-t model of the filter's innovations, for
  `FilterSettings(robust_dof=…, robust_scale=…)`.
- `estimate_pixel_variance` — a stereo camera's keypoint noise from the epipolar residuals
  of its own images.

The simulated studies' own rules (`experiments.calibrate_kappa`,
`experiments.calibrate_match_correlation`) stay with the studies: they calibrate on the
studies' simulated worlds, not on the user's data.
"""

from ..stereo._features import estimate_pixel_variance as estimate_pixel_variance
from ._laser_log import (
    LogCalibration as LogCalibration,
    OdometryNoise as OdometryNoise,
    OdometrySource as OdometrySource,
    calibrate_log as calibrate_log,
    fit_mount as fit_mount,
    fit_odometry_noise as fit_odometry_noise,
)
from ._match_scales import (
    MatchScaleFit as MatchScaleFit,
    fit_match_covariance_scales as fit_match_covariance_scales,
)
from ._matcher import (
    TUNABLE_FIELDS as TUNABLE_FIELDS,
    MatcherTuning as MatcherTuning,
    gaussian_nll as gaussian_nll,
    matcher_nll as matcher_nll,
    tune_matcher as tune_matcher,
)
from ._student_t import (
    StudentTFit as StudentTFit,
    fit_innovation_t as fit_innovation_t,
)
