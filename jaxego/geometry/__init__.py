r"""Geometry: SE(2) pose vectors, wxyz quaternions, SO(3) and SE(3).

**One tangent order, translation first.** An SE(2) pose or increment is $(x, y, \theta)$; an
SE(3) tangent is $(v, \omega)$ as in jaxlie; a registration's covariance is that of
$(\delta T, \delta\omega)$ with $R = \exp([\delta\omega]_\times)\hat R$,
$T = \hat T + \delta T$. Every covariance jaxego returns (scan matches, ego-motions, poses,
registrations, ICP, the registration CRLB) is ordered the same way: translation (length²)
first, then rotation (radians²).
"""

from ._quaternion import (
    matrix_to_quaternion as matrix_to_quaternion,
    quaternion_conjugate as quaternion_conjugate,
    quaternion_multiply as quaternion_multiply,
    quaternion_normalize as quaternion_normalize,
    quaternion_rotate as quaternion_rotate,
    quaternion_to_matrix as quaternion_to_matrix,
)
from ._se2 import (
    se2_apply as se2_apply,
    se2_between as se2_between,
    se2_compose as se2_compose,
    se2_inverse as se2_inverse,
    se2_to_matrix as se2_to_matrix,
)
from ._se3 import (
    se3_apply as se3_apply,
    se3_compose as se3_compose,
    se3_exp as se3_exp,
    se3_from_rotation_translation as se3_from_rotation_translation,
    se3_inverse as se3_inverse,
    se3_log as se3_log,
)
from ._so3 import (
    from_euler as from_euler,
    hat as hat,
    rotation_angle as rotation_angle,
    so3_exp as so3_exp,
    so3_left_jacobian as so3_left_jacobian,
    so3_log as so3_log,
    to_euler as to_euler,
)
