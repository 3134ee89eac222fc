"""Shared jaxtyping aliases (shapes in the papers' language)."""

from jaxtyping import Array, ArrayLike, Bool, Float, Int, Key, PRNGKeyArray, UInt32

#: a batch of PRNG keys (new-style typed keys or raw uint32 pairs)
PRNGKeys = Key[Array, " num_keys"] | UInt32[Array, "num_keys 2"]
Scalar = Float[Array, ""]
ScalarLike = Float[ArrayLike, ""] | float
Pose2 = Float[Array, "3"]
Cov3 = Float[Array, "3 3"]
Cov6 = Float[Array, "6 6"]
Rotation = Float[Array, "3 3"]
Quaternion = Float[Array, "4"]
Vector3 = Float[Array, "3"]
Points3 = Float[Array, "num_points 3"]
PointCovs = Float[Array, "num_points 3 3"]
Pixels = Float[Array, "num_points 3"]
PointMask = Bool[Array, "num_points"]

__all__ = [
    "Array",
    "ArrayLike",
    "Bool",
    "Cov3",
    "Cov6",
    "Float",
    "Int",
    "PRNGKeyArray",
    "PRNGKeys",
    "Pixels",
    "PointCovs",
    "PointMask",
    "Points3",
    "Pose2",
    "Quaternion",
    "Rotation",
    "Scalar",
    "ScalarLike",
    "Vector3",
]
