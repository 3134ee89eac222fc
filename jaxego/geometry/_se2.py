r"""SE(2) pose vectors $X = (x, y, \theta)$ with composition ⊕, inverse ⊖ and `between`.

`compose(a, b)` is $a \oplus b$: the pose $b$, given in frame $a$, expressed in $a$'s parent
frame. Angles are wrapped to $[-\pi, \pi)$. All functions broadcast over leading axes.
"""

import jax.numpy as jnp
from jaxtyping import Array, Float

from .._angles import wrap_angle


def se2_compose(a: Float[Array, "... 3"], b: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
    r"""$a \oplus b = (x_a + c x_b - s y_b,\; y_a + s x_b + c y_b,\; \theta_a + \theta_b)$."""
    c, s = jnp.cos(a[..., 2]), jnp.sin(a[..., 2])
    x = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    y = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    return jnp.stack([x, y, wrap_angle(a[..., 2] + b[..., 2])], axis=-1)


def se2_inverse(a: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
    r"""$\ominus a$, so that $\ominus a \oplus a = 0$."""
    c, s = jnp.cos(a[..., 2]), jnp.sin(a[..., 2])
    x = -c * a[..., 0] - s * a[..., 1]
    y = s * a[..., 0] - c * a[..., 1]
    return jnp.stack([x, y, wrap_angle(-a[..., 2])], axis=-1)


def se2_between(a: Float[Array, "... 3"], b: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
    r"""$\ominus a \oplus b$: pose $b$ expressed in the frame of pose $a$."""
    return se2_compose(se2_inverse(a), b)


def se2_to_matrix(a: Float[Array, "3"]) -> Float[Array, "3 3"]:
    """Homogeneous 3×3 matrix of a pose vector."""
    c, s = jnp.cos(a[2]), jnp.sin(a[2])
    return jnp.array([[c, -s, a[0]], [s, c, a[1]], [0.0, 0.0, 1.0]], dtype=a.dtype)


def se2_apply(a: Float[Array, "3"], points: Float[Array, "... 2"]) -> Float[Array, "... 2"]:
    """Map 2D points from frame $a$ to its parent frame."""
    c, s = jnp.cos(a[2]), jnp.sin(a[2])
    rot = jnp.stack([jnp.stack([c, -s]), jnp.stack([s, c])])
    return points @ rot.T + a[:2]
