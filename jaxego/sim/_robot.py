r"""A differential-drive robot: trajectories, odometry with slip, injected odometry errors.

A control is $(d, \Delta\theta)$: distance travelled by the axle centre and heading change
over one step (a circular arc). The two wheels travel $d_{l,r} = d \mp \Delta\theta\,B/2$
($B$ the wheel base). Odometry integrates *measured* wheel distances, which slip:
$\tilde d_w = d_w + \varepsilon_w$, $\varepsilon_w \sim \mathcal N(0, k_w^2 |d_w|)$, plus a
lateral slip $\varepsilon_\perp \sim \mathcal N(0, k_\perp^2 |d|)$ across the direction of
travel — so the 3×3 covariance of an odometry increment is full rank and grows linearly with
the distance travelled. `injected_errors` add errors *outside* that model (paper A's robot
"went over a cord").
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
from jaxtyping import Array, ArrayLike, Float, PRNGKeyArray

from ..geometry import se2_between, se2_compose
from ..sensors._models import _as_float


class DifferentialDrive(eqx.Module):
    r"""Odometry model of a differential-drive robot (traced fields, mm and rad).

    Attributes:
        wheel_base: $B$, distance between the wheels (mm).
        wheel_slip: $k_w$, wheel-distance noise per √mm (so σ = k_w √|d_w|).
        lateral_slip: $k_\perp$, sideways slip per √mm of travel.
    """

    wheel_base: Float[Array, ""] = eqx.field(converter=_as_float, default=400.0)
    wheel_slip: Float[Array, ""] = eqx.field(converter=_as_float, default=0.4)
    lateral_slip: Float[Array, ""] = eqx.field(converter=_as_float, default=0.3)


class Odometry(eqx.Module):
    """Odometry increments `(T, 3)` (pose of step t+1 in the frame of step t) and their
    covariances `(T, 3, 3)` (the model's, which does not know injected errors).
    """

    increments: Float[Array, "num_steps 3"]
    covariances: Float[Array, "num_steps 3 3"]


def arc_increment(control: Float[Array, "2"]) -> Float[Array, "3"]:
    r"""Pose change of a circular arc $(d, \Delta\theta)$: chord $2\frac{d}{\Delta\theta}
    \sin\frac{\Delta\theta}{2}$ at heading $\Delta\theta/2$ (NaN-free at $\Delta\theta = 0$).
    """
    d, dth = control[0], control[1]
    half = 0.5 * dth
    small = jnp.abs(half) < 1e-4
    safe = jnp.where(small, 1.0, half)
    sinc = jnp.where(small, 1.0 - half**2 / 6.0, jnp.sin(safe) / safe)
    chord = d * sinc
    return jnp.stack([chord * jnp.cos(half), chord * jnp.sin(half), dth])


def drive(start_pose: Float[Array, "3"], controls: Float[Array, "num_steps 2"]):
    """True poses `(T + 1, 3)` from a start pose and arc controls `(T, 2)` (one `lax.scan`)."""

    def step(pose, control):
        nxt = se2_compose(pose, arc_increment(control))
        return nxt, nxt

    _, poses = jax.lax.scan(step, start_pose, controls)
    return jnp.concatenate([start_pose[None], poses])


def straight_controls(num_steps: int, step_length: float, dtype=None) -> Float[Array, "n 2"]:
    """`num_steps` straight steps of `step_length` (mm)."""
    dtype = dtype or jnp.result_type(float)
    return jnp.stack(
        [jnp.full((num_steps,), step_length, dtype), jnp.zeros((num_steps,), dtype)], axis=-1
    )


def _increment_from_noise(
    control: Float[Array, "2"], noise: Float[Array, "3"], robot: DifferentialDrive
) -> Float[Array, "3"]:
    """Increment integrated from wheel distances perturbed by `noise = (ε_l, ε_r, ε_⊥)`."""
    d, dth = control[0], control[1]
    half_b = 0.5 * robot.wheel_base
    d_l = d - dth * half_b + noise[0]
    d_r = d + dth * half_b + noise[1]
    inc = arc_increment(jnp.stack([0.5 * (d_l + d_r), (d_r - d_l) / robot.wheel_base]))
    h = 0.5 * inc[2]
    return inc + noise[2] * jnp.stack([-jnp.sin(h), jnp.cos(h), jnp.zeros_like(h)])


def _noise_std(control: Float[Array, "2"], robot: DifferentialDrive) -> Float[Array, "3"]:
    d, dth = control[0], control[1]
    half_b = 0.5 * robot.wheel_base
    tiny = 1e-9
    wheels = jnp.stack([jnp.abs(d - dth * half_b), jnp.abs(d + dth * half_b)])
    lat = jnp.abs(d)[None]
    return jnp.concatenate(
        [robot.wheel_slip * jnp.sqrt(wheels + tiny), robot.lateral_slip * jnp.sqrt(lat + tiny)]
    )


def odometry_covariance(
    control: Float[Array, "2"], robot: DifferentialDrive
) -> Float[Array, "3 3"]:
    r"""First-order covariance of one odometry increment ($J\,\mathrm{diag}(\sigma^2)J^T$,
    $J$ by `jax.jacfwd` with respect to the three slip noises).
    """
    zero = jnp.zeros((3,), control.dtype)
    jac = jax.jacfwd(_increment_from_noise, argnums=1)(control, zero, robot)
    std = _noise_std(control, robot)
    cov = (jac * std**2) @ jac.T
    return 0.5 * (cov + cov.T)


def controls_from_poses(poses: Float[Array, "n 3"]) -> Float[Array, "n-1 2"]:
    r"""Arc controls $(d, \Delta\theta)$ that reproduce consecutive poses (inverse of `drive`
    for arc motions).
    """
    inc = se2_between(poses[:-1], poses[1:])
    chord = jnp.sqrt(inc[:, 0] ** 2 + inc[:, 1] ** 2)
    half = 0.5 * inc[:, 2]
    small = jnp.abs(half) < 1e-4
    safe = jnp.where(small, 1.0, half)
    sinc = jnp.where(small, 1.0 - half**2 / 6.0, jnp.sin(safe) / safe)
    return jnp.stack([chord / sinc, inc[:, 2]], axis=-1)


def simulate_odometry(
    key: PRNGKeyArray,
    controls: Float[Array, "num_steps 2"],
    robot: DifferentialDrive,
    *,
    injected_errors: Float[ArrayLike, "num_steps 3"] | None = None,
) -> Odometry:
    """Noisy odometry of the true arc controls.

    Args:
        key: PRNG key.
        controls: the *true* arc controls `(T, 2)` (see `drive`, `controls_from_poses`).
        robot: the odometry model.
        injected_errors: optional `(T, 3)` errors added to the measured increments (outside
            the noise model: they do not enter `covariances`).

    Returns:
        `Odometry(increments, covariances)`.
    """
    noise = jr.normal(key, (controls.shape[0], 3), controls.dtype)
    std = jax.vmap(_noise_std, in_axes=(0, None))(controls, robot)
    inc = jax.vmap(_increment_from_noise, in_axes=(0, 0, None))(controls, noise * std, robot)
    if injected_errors is not None:
        inc = inc + jnp.asarray(injected_errors, controls.dtype)
    cov = jax.vmap(odometry_covariance, in_axes=(0, None))(controls, robot)
    return Odometry(increments=inc, covariances=cov)


def cord_bump(num_steps: int, step: int, error, dtype=None) -> Float[Array, "num_steps 3"]:
    """Injected-error array: zero except `error = (dx, dy, dθ)` at `step` (the robot went
    over a cord, paper A §IV-A).
    """
    dtype = dtype or jnp.result_type(float)
    return jnp.zeros((num_steps, 3), dtype).at[step].set(jnp.asarray(error, dtype))


def dead_reckoning(start_pose: Float[Array, "3"], increments: Float[Array, "n 3"]):
    """Poses `(n + 1, 3)` accumulated from relative increments (one `lax.scan`)."""

    def step(pose, inc):
        nxt = se2_compose(pose, inc)
        return nxt, nxt

    _, poses = jax.lax.scan(step, start_pose, increments)
    return jnp.concatenate([start_pose[None], poses])
