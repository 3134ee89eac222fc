"""Paper B on real images: SIFT stereo front end, RANSAC and ICP on 3D points, stereo odometry."""

from ._features import (
    FeatureParameters as FeatureParameters,
    StereoFeatures as StereoFeatures,
    detect_sift as detect_sift,
    match_features as match_features,
    ratio_matches as ratio_matches,
    stereo_features as stereo_features,
)
from ._icp import IcpSolution as IcpSolution, icp as icp
from ._odometry import (
    StepParameters as StepParameters,
    StereoOdometrySolution as StereoOdometrySolution,
    StereoStep as StereoStep,
    frame_features as frame_features,
    stereo_odometry as stereo_odometry,
    stereo_step as stereo_step,
)
from ._ransac import (
    RansacSolution as RansacSolution,
    mahalanobis_distances as mahalanobis_distances,
    ransac_rigid as ransac_rigid,
    sample_without_replacement as sample_without_replacement,
    weighted_horn as weighted_horn,
)
