r"""Registration objectives of paper B §III: per-point innovation covariances $S_i(R)$.

Every objective is $E(R, T) = \sum_i v_i^T S_i^{-1} v_i$ with innovation
$v_i = M_t^i - R M_{t-1}^i - T$ (paper B eq. 4); they differ only in $S_i$.
"""

import abc

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._fusion import small_matmul
from .._linalg import sqrtm_spd


class AbstractRegistrationObjective(eqx.Module):
    """Interface: how the per-point innovation covariance $S_i$ depends on $R$."""

    name: eqx.AbstractClassVar[str]
    needs_covariances: eqx.AbstractClassVar[bool]

    @abc.abstractmethod
    def precompute(
        self, src_cov: Float[Array, "n 3 3"], dst_cov: Float[Array, "n 3 3"]
    ) -> Float[Array, "n 2 3 3"]:
        """Rotation-independent per-point data (done once per solve)."""

    @abc.abstractmethod
    def innovation_covariance(
        self, rotation: Float[Array, "3 3"], aux: Float[Array, "2 3 3"]
    ) -> Float[Array, "3 3"]:
        """$S_i(R)$ for one point from its precomputed data."""


class Euclidean(AbstractRegistrationObjective):
    """$S_i = I$: the plain sum of squared distances (paper B eq. 2); closed form exists."""

    name = "euclidean"
    needs_covariances = False

    def precompute(self, src_cov, dst_cov):
        return jnp.stack([src_cov, dst_cov], axis=1)

    def innovation_covariance(self, rotation, aux):
        return jnp.eye(3, dtype=rotation.dtype)


class MaximumLikelihood(AbstractRegistrationObjective):
    r"""$S_i = R \Sigma_{t-1,i} R^T + \Sigma_{t,i}$ (paper B eqs. 5 and 7)."""

    name = "ml"
    needs_covariances = True

    def precompute(self, src_cov, dst_cov):
        return jnp.stack([src_cov, dst_cov], axis=1)

    def innovation_covariance(self, rotation, aux):
        src_cov, dst_cov = aux[0], aux[1]
        return small_matmul(small_matmul(rotation, src_cov), rotation.T) + dst_cov


class Mahalanobis(AbstractRegistrationObjective):
    r"""Paper B eq. 9 in a positive-definite matrix form.

    Eq. 9 assumes the two measurements are almost perfectly correlated, so that — as for
    scalars, $\mathrm{Var}(a - b) = (\sigma_a - \sigma_b)^2$ at correlation 1 — the innovation
    covariance is "$\sigma_{M_t} + R\sigma_{M_{t-1}}R^T - 2\sqrt{\sigma_{M_t}}\sqrt{R\sigma_{M_{t-1}}R^T}$".
    Its literal matrix reading is neither symmetric nor PSD in general. We use the
    correlation-1 covariance of $a - b$ with $a = \Sigma_t^{1/2} z$, $b = R\Sigma_{t-1}^{1/2}R^T z$:

    $$S_i = D_i D_i^T + \epsilon\,\bar\sigma_i^2 I,\qquad
      D_i = \Sigma_{t,i}^{1/2} - R\,\Sigma_{t-1,i}^{1/2} R^T,\qquad
      \bar\sigma_i^2 = \tfrac{1}{6}\mathrm{tr}(\Sigma_{t,i} + \Sigma_{t-1,i}),$$

    with symmetric square roots (`sqrtm_spd`, NaN-free gradients) and the floor
    $\epsilon$ (`floor`, default 0.05) that keeps $S_i$ positive definite when the two
    covariances nearly cancel (a camera at rest). $S_i$ depends on $R$ like the ML form.

    References:
        Paper B, §III.C, eq. 9.
    """

    floor: float = 0.05
    name = "mahalanobis"
    needs_covariances = True

    def precompute(self, src_cov, dst_cov):
        sq = jax.vmap(sqrtm_spd)
        return jnp.stack([sq(src_cov), sq(dst_cov)], axis=1)

    def innovation_covariance(self, rotation, aux):
        src_sqrt, dst_sqrt = aux[0], aux[1]
        d = dst_sqrt - small_matmul(small_matmul(rotation, src_sqrt), rotation.T)
        mean_var = (jnp.sum(src_sqrt * src_sqrt) + jnp.sum(dst_sqrt * dst_sqrt)) / 6.0
        return small_matmul(d, d.T) + self.floor * mean_var * jnp.eye(3, dtype=rotation.dtype)


_OBJECTIVES = {"euclidean": Euclidean, "ml": MaximumLikelihood, "mahalanobis": Mahalanobis}


def get_objective(
    objective: "str | AbstractRegistrationObjective",
) -> AbstractRegistrationObjective:
    """Objective instance from a name (`"euclidean"`, `"mahalanobis"`, `"ml"`) or instance."""
    if isinstance(objective, AbstractRegistrationObjective):
        return objective
    try:
        return _OBJECTIVES[objective]()
    except (KeyError, TypeError):
        raise ValueError(
            f"objective must be one of {sorted(_OBJECTIVES)} or an "
            f"AbstractRegistrationObjective, got {objective!r}"
        ) from None
