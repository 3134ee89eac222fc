r"""Simulated CARMEN laser logs: a robot drives a 2D world and logs laser scans and odometry.

The log is a `jaxego.io.CarmenLog` — what `read_carmen` returns for a real log, in metres and
seconds — so the laser pipeline (`jaxego.pipelines.laser_odometry`, `jaxego laser-odometry`)
runs on it unchanged, and `jaxego.io.write_carmen` writes it as a `.clf` file. The truth
comes with it. The beams follow the old `FLASER` convention of the classic logs
(`jaxego.io.flaser_bearings`: 180 beams at 1°, 360 or 361 beams at 0.5°, over 180° from
−90°), whichever message the log is written as.

The world, the robot and the noise models are the simulator's (millimetres inside:
`World2D`, `DifferentialDrive`, `LaserSensor`); only the returned log is in metres.
"""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray

from ..io import CarmenLog, flaser_bearings
from ..sensors import LaserSensor
from ._robot import DifferentialDrive, dead_reckoning, drive, simulate_odometry
from ._world2d import World2D, simulate_range_profile

MM = 1000.0  # millimetres a metre


def simulate_laser_log(
    key: PRNGKeyArray,
    world: World2D,
    start_pose: Float[Array, "3"],
    controls: Float[Array, "T1 2"],
    *,
    robot: DifferentialDrive | None = None,
    sigma: float = 10.0,
    num_beams: int = 180,
    max_range: float = 8000.0,
    rate_hz: float = 10.0,
    message: str = "FLASER",
    dropout: float = 0.03,
    outlier_fraction: float = 0.02,
    start_time: float = 1000.0,
) -> tuple[CarmenLog, np.ndarray]:
    """Drive `controls` from `start_pose` in `world`; log a laser scan and odometry per pose.

    Args:
        key: PRNG key.
        world: the 2D world (mm).
        start_pose: `(3,)` true start pose `(x, y, θ)` (mm, rad); the odometry starts there too.
        controls: `(T - 1, 2)` true arc controls `(distance mm, turn rad)` (see `sim.drive`).
        robot: odometry noise model (default `DifferentialDrive()`).
        sigma: laser range noise σ (mm).
        num_beams: beams a scan over 180° (`flaser_bearings`).
        max_range: laser range limit (mm); nothing hit within it is a missing reading.
        rate_hz: scan rate; scan t is logged at `start_time + t / rate_hz` (ipc and logger).
        message: `"FLASER"` or `"ROBOTLASER1"` (what `write_carmen` writes).
        dropout: probability that a reading is missing (`sim.simulate_range_profile`).
        outlier_fraction: probability that a reading is a false, too near range.
        start_time: ipc timestamp of the first scan (s).

    Returns:
        `(log, true_poses)`: the `CarmenLog` (metres; missing readings `nan`) and the `(T, 3)`
        true laser poses (metres, rad) in the world frame.

    Raises:
        ValueError: bad `num_beams`, `rate_hz`, `sigma`, `max_range`, `dropout`,
            `outlier_fraction`, `start_time`, `message`, `start_pose` or `controls` (shape,
            dtype).
    """
    if message not in ("FLASER", "ROBOTLASER1"):
        raise ValueError(f"message must be 'FLASER' or 'ROBOTLASER1', got {message!r}")
    if not (isinstance(num_beams, int) and num_beams >= 2):
        raise ValueError(f"num_beams must be an int >= 2, got {num_beams!r}")
    for name, value in (("rate_hz", rate_hz), ("sigma", sigma), ("max_range", max_range)):
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be positive and finite, got {value!r}")
    for name, value in (("dropout", dropout), ("outlier_fraction", outlier_fraction)):
        if not 0.0 <= value <= 1.0:
            raise ValueError(f"{name} must be a probability in [0, 1], got {value!r}")
    if not math.isfinite(start_time):
        raise ValueError(f"start_time must be finite, got {start_time!r}")
    controls = jnp.asarray(controls)
    if controls.ndim != 2 or controls.shape[1] != 2 or controls.shape[0] < 1:
        raise ValueError(f"controls must have shape (T - 1, 2) with T >= 2, got {controls.shape}")
    if not jnp.issubdtype(controls.dtype, jnp.floating):
        raise ValueError(f"controls must be floating point, got {controls.dtype}")
    if jnp.shape(start_pose) != (3,):
        raise ValueError(f"start_pose must have shape (3,), got {jnp.shape(start_pose)}")
    robot = DifferentialDrive() if robot is None else robot
    start_pose = jnp.asarray(start_pose, controls.dtype)
    bearing_min, bearing_step = flaser_bearings(num_beams)
    poses, odometry_poses, profiles = _drive_and_scan(
        key, world, start_pose, controls, robot, LaserSensor(sigma), num_beams=num_beams,
        bearing_min=bearing_min, bearing_step=bearing_step, max_range=max_range,
        dropout=dropout, outlier_fraction=outlier_fraction,
    )  # fmt: skip
    to_metres = np.array([1 / MM, 1 / MM, 1.0])
    truth = np.asarray(poses, np.float64) * to_metres
    odometry = np.asarray(odometry_poses, np.float64) * to_metres
    valid = np.asarray(profiles.valid)
    ranges = np.where(valid, np.asarray(profiles.values, np.float64) / MM, np.nan)
    times = start_time + np.arange(truth.shape[0]) / rate_hz
    log = CarmenLog(
        timestamps=times,
        logger_timestamps=times - start_time,
        ranges=ranges,
        valid=valid,
        laser_poses=odometry,
        robot_poses=odometry.copy(),
        bearing_offsets=np.zeros(truth.shape[0]),
        line_numbers=np.arange(truth.shape[0]),
        odometry_timestamps=times.copy(),
        odometry_poses=odometry.copy(),
        bearing_min=bearing_min,
        bearing_step=bearing_step,
        max_range=max_range / MM,
        message=message,
        beam_counts=((num_beams, truth.shape[0]),),
    )
    return log, truth


@eqx.filter_jit
def _drive_and_scan(key, world, start_pose, controls, robot, sensor, *, num_beams, bearing_min,
                    bearing_step, max_range, dropout, outlier_fraction):  # fmt: skip
    """True poses, odometry poses (mm) and range profiles; one compiled program per shape."""
    k_odo, k_scan = jr.split(key)
    poses = drive(start_pose, controls)
    odo = simulate_odometry(k_odo, controls, robot)
    profiles = jax.vmap(
        lambda kk, p: simulate_range_profile(
            kk, world, p, sensor, num_bearings=num_beams, bearing_min=bearing_min,
            bearing_step=bearing_step, max_range=max_range, dropout=dropout,
            outlier_fraction=outlier_fraction,
        )
    )(jr.split(k_scan, poses.shape[0]), poses)  # fmt: skip
    return poses, dead_reckoning(start_pose, odo.increments), profiles
