"""The solution type shared by every registration solver."""

import equinox as eqx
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
            $(\delta\omega, \delta T)$ — rotation first, radians² then unit².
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
