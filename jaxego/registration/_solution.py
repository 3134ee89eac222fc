"""The solution type shared by every registration solver, and its tangent order."""

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from .._results import RESULTS


class RegistrationSolution(eqx.Module):
    r"""Rigid motion `dst ≈ rotation @ src + translation` and its uncertainty.

    Attributes:
        rotation: `(3, 3)` rotation matrix $R$.
        quaternion: `(4,)` unit quaternion of $R$, wxyz, $w \ge 0$.
        translation: `(3,)` translation $T$ (same unit as the points).
        covariance: `(6, 6)` covariance of the estimate in the tangent convention
            $R = \exp([\delta\omega]_\times)\hat R$, $T = \hat T + \delta T$, ordered
            $(\delta T, \delta\omega)$ — translation first (unit²), then rotation
            (radians²): jaxego's one tangent order (`jaxego.geometry`).
        cost: value of the solver's objective at the solution.
        residual: RMS Euclidean residual $\sqrt{\mathrm{mean}_i |M_t^i - R M_{t-1}^i - T|^2}$
            over the valid points (the quantity of paper B's Fig. 1).
        num_steps: iterations taken (0 for the closed form).
        result: a `RESULTS` code; not `successful` ⇒ values are finite fallbacks.
    """

    rotation: Float[Array, "3 3"]
    quaternion: Float[Array, "4"]
    translation: Float[Array, "3"]
    covariance: Float[Array, "6 6"]
    cost: Float[Array, ""]
    residual: Float[Array, ""]
    num_steps: Int[Array, ""]
    result: RESULTS


def translation_first(cov: Float[Array, "... 6 6"]) -> Float[Array, "... 6 6"]:
    r"""A `(6, 6)` covariance computed rotation first, $(\delta\omega, \delta T)$ (as the
    Jacobians $[\,[RX]_\times,\ -I\,]$ of paper B's derivations are written), in the public
    order $(\delta T, \delta\omega)$; applied twice it is the identity."""
    return jnp.roll(jnp.roll(cov, 3, axis=-1), 3, axis=-2)
