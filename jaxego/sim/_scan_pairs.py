r"""Simulated scan pairs with a known relative pose (for tests, studies and notebooks).

A `ScanScene` is a world, a set of poses where the robot may stand (its path), the sensor and
the motion statistics. `simulate_scan_pair` draws a previous pose near the path, a true
relative motion $X_t^{(t-1)}$, the two range profiles, and a prior drawn so that the truth
is distributed as $\mathcal N(\mu, \Sigma)$ around it — the situation in which a consistent
matcher's NEES is $\chi^2(3)$.
"""

import math

import equinox as eqx
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray

from ..geometry import se2_compose
from ..sensors import AbstractSensorModel, RangeProfile, paper_a_omnistereo
from ._world2d import World2D, cluttered_room, corridor, simulate_range_profile


class ScanScene(eqx.Module):
    """Where and how scan pairs are simulated (mm, rad).

    Attributes:
        world: the 2D world.
        path: `(Q, 3)` poses on the robot's path; a trial starts near one of them.
        sensor: range-profile sensor model.
        motion_mean: `(3,)` mean true relative motion (robot frame).
        motion_std: `(3,)` its spread.
        prior_std: `(3,)` standard deviations of the prior (odometry) error.
        jitter: `(3,)` spread of the previous pose around the path.
        num_bearings: static M.
        dropout: static probability of a missing reading.
        outlier_fraction: static probability of a false reading.
    """

    world: World2D
    path: Float[Array, "num_path 3"]
    sensor: AbstractSensorModel
    motion_mean: Float[Array, "3"]
    motion_std: Float[Array, "3"]
    prior_std: Float[Array, "3"]
    jitter: Float[Array, "3"]
    num_bearings: int = eqx.field(static=True, default=360)
    dropout: float = eqx.field(static=True, default=0.03)
    outlier_fraction: float = eqx.field(static=True, default=0.02)

    @property
    def prior_cov(self) -> Float[Array, "3 3"]:
        """Diagonal prior covariance."""
        return jnp.diag(self.prior_std**2)


def _f(x):
    return jnp.asarray(x, dtype=jnp.result_type(float))


_STATIC = ("num_bearings", "dropout", "outlier_fraction")


def corridor_scene(*, sensor: AbstractSensorModel | None = None, **kwargs) -> ScanScene:
    """The corridor preset; the robot drives along +y near the centre line (paper A §IV-A)."""
    ys = np.linspace(-1500.0, 7000.0, 64)
    path = np.stack([np.zeros_like(ys), ys, np.full_like(ys, math.pi / 2)], -1)
    defaults = dict(
        motion_mean=_f([200.0, 0.0, 0.0]),
        motion_std=_f([30.0, 20.0, 0.02]),
        prior_std=_f([60.0, 60.0, 0.03]),
        jitter=_f([150.0, 100.0, 0.05]),
    )
    defaults.update({k: v if k in _STATIC else _f(v) for k, v in kwargs.items()})
    return ScanScene(
        world=corridor(), path=_f(path), sensor=sensor or paper_a_omnistereo(), **defaults
    )


def room_loop(size=(8000.0, 6000.0), inset: float = 1500.0, num: int = 96) -> np.ndarray:
    """Poses `(num, 3)` on a rectangular loop `inset` inside a room, heading along it."""
    w, h = size[0] / 2 - inset, size[1] / 2 - inset
    corners = np.array([[-w, -h], [w, -h], [w, h], [-w, h], [-w, -h]])
    seg = np.linalg.norm(np.diff(corners, axis=0), axis=1)
    s = np.linspace(0, seg.sum(), num, endpoint=False)
    out = []
    for si in s:
        i = np.searchsorted(np.cumsum(seg), si, side="right")
        t = (si - np.concatenate([[0], np.cumsum(seg)])[i]) / seg[i]
        d = corners[i + 1] - corners[i]
        xy = corners[i] + t * d
        out.append([xy[0], xy[1], math.atan2(d[1], d[0])])
    return np.asarray(out)


def loop_controls(
    step: float = 150.0, *, turn_step: float = math.radians(10.0), turn_length: float = 20.0,
    size=(8000.0, 6000.0), inset: float = 1500.0,
) -> Float[Array, "T 2"]:  # fmt: skip
    """Arc controls `(T, 2)` (distance, turn) of one lap of `room_loop`'s rectangle from its
    first pose, `room_loop(size, inset)[0]`: straight sides in steps of about `step`, each
    corner a quarter turn in steps of `turn_step` over `turn_length` (a robot turning on the
    spot, not in one step)."""
    sides = (size[0] - 2 * inset, size[1] - 2 * inset) * 2
    out = []
    for side in sides:
        n = max(1, int(round(side / step)))
        out += [(side / n, 0.0)] * n
        out += [(turn_length, turn_step)] * int(round(math.pi / 2 / turn_step))
    return jnp.asarray(out, dtype=jnp.result_type(float))


def cluttered_room_scene(
    key: PRNGKeyArray, *, sensor: AbstractSensorModel | None = None, **kwargs
) -> ScanScene:
    """The cluttered-room preset (paper A §IV-B): random boxes kept clear of a loop path."""
    path = room_loop()
    world = cluttered_room(key, clear_path=_f(np.concatenate([path[:, :2], path[:1, :2]])))
    defaults = dict(
        motion_mean=_f([200.0, 0.0, 0.0]),
        motion_std=_f([30.0, 20.0, 0.02]),
        prior_std=_f([60.0, 60.0, 0.03]),
        jitter=_f([100.0, 100.0, 0.3]),
    )
    defaults.update({k: v if k in _STATIC else _f(v) for k, v in kwargs.items()})
    return ScanScene(world=world, path=_f(path), sensor=sensor or paper_a_omnistereo(), **defaults)


class ScanPair(eqx.Module):
    """One simulated pair: profiles, true relative pose, prior, and the previous world pose."""

    current: RangeProfile
    previous: RangeProfile
    truth: Float[Array, "3"]
    prior_mean: Float[Array, "3"]
    prior_cov: Float[Array, "3 3"]
    previous_pose: Float[Array, "3"]


def simulate_scan_pair(key: PRNGKeyArray, scene: ScanScene) -> ScanPair:
    r"""Draw one scan pair from a scene (works under `jit`/`vmap` over `key`).

    The truth is $X = m + s\odot\varepsilon_1$ (motion mean/std), the prior mean
    $\mu = X + \sigma\odot\varepsilon_2$ with covariance $\mathrm{diag}(\sigma^2)$.
    """
    k_pose, k_jit, k_motion, k_prior, k_prev, k_cur = jr.split(key, 6)
    dtype = scene.path.dtype
    i = jr.randint(k_pose, (), 0, scene.path.shape[0])
    previous_pose = scene.path[i] + scene.jitter * jr.normal(k_jit, (3,), dtype)
    truth = scene.motion_mean + scene.motion_std * jr.normal(k_motion, (3,), dtype)
    prior_mean = truth + scene.prior_std * jr.normal(k_prior, (3,), dtype)
    kw = dict(num_bearings=scene.num_bearings, dropout=scene.dropout,
              outlier_fraction=scene.outlier_fraction)  # fmt: skip
    previous = simulate_range_profile(k_prev, scene.world, previous_pose, scene.sensor, **kw)
    current_pose = se2_compose(previous_pose, truth)
    current = simulate_range_profile(k_cur, scene.world, current_pose, scene.sensor, **kw)
    return ScanPair(current, previous, truth, prior_mean, scene.prior_cov, previous_pose)
