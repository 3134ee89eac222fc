"""Simulated robot runs: true trajectory, odometry with slip, range profiles (paper A §IV)."""

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
from jaxtyping import Array, Float, PRNGKeyArray

from .._compiled import compiled
from ..geometry import se2_between
from ..sensors import AbstractSensorModel, RangeProfile
from ._robot import DifferentialDrive, drive, simulate_odometry
from ._world2d import World2D, simulate_range_profile


class RobotRun(eqx.Module):
    """One simulated run in the input format of `jaxego.run_egomotion`.

    Attributes:
        profiles: stacked range profiles `(T, M)`.
        odometry: `(T, 3)` measured motion from scan t-1 to t in frame t-1 (row 0 zero).
        odometry_cov: `(T, 3, 3)` its model covariance (row 0 zero).
        true_poses: `(T, 3)` world poses.
        true_relative: `(T, 3)` true poses in the first scan's frame.
    """

    profiles: RangeProfile
    odometry: Float[Array, "T 3"]
    odometry_cov: Float[Array, "T 3 3"]
    true_poses: Float[Array, "T 3"]
    true_relative: Float[Array, "T 3"]


@compiled
def simulate_run(
    key: PRNGKeyArray,
    world: World2D,
    start_pose: Float[Array, "3"],
    controls: Float[Array, "T1 2"],
    sensor: AbstractSensorModel,
    robot: DifferentialDrive,
    *,
    injected_errors: Float[Array, "T1 3"] | None = None,
    num_bearings: int = 360,
    dropout: float = 0.03,
    outlier_fraction: float = 0.02,
) -> RobotRun:
    """Drive `controls` from `start_pose`, measure odometry and one profile per pose.

    Works under `jit`/`vmap` over `key` (and the traced arguments).
    """
    k_odo, k_scan = jr.split(key)
    poses = drive(start_pose, controls)
    odo = simulate_odometry(k_odo, controls, robot, injected_errors=injected_errors)
    keys = jr.split(k_scan, poses.shape[0])
    profiles = jax.vmap(
        lambda kk, p: simulate_range_profile(
            kk, world, p, sensor, num_bearings=num_bearings, dropout=dropout,
            outlier_fraction=outlier_fraction,
        )
    )(keys, poses)  # fmt: skip
    zero = jnp.zeros((1, 3), poses.dtype)
    return RobotRun(
        profiles=profiles,
        odometry=jnp.concatenate([zero, odo.increments]),
        odometry_cov=jnp.concatenate([jnp.zeros((1, 3, 3), poses.dtype), odo.covariances]),
        true_poses=poses,
        true_relative=se2_between(poses[0][None], poses),
    )
