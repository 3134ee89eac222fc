r"""Trajectory accuracy: ATE (Umeyama-aligned), RPE and Kümmerle relation errors.

- **ATE** (absolute trajectory error, evo's APE on the translation part): the estimate's
  positions are aligned to the reference by the least-squares similarity of Umeyama (1991),
  $\min_{s,R,t} \sum_i \lVert p^{ref}_i - (s R p^{est}_i + t)\rVert^2$ (SE(3): $s = 1$), and
  the error of pose $i$ is $\lVert p^{ref}_i - (s R p^{est}_i + t)\rVert$.
- **RPE** (relative pose error, TUM RGB-D / evo): for index pairs $(i, j)$,
  $E = (Q_i^{-1} Q_j)^{-1} (P_i^{-1} P_j)$ with $Q$ the reference and $P$ the estimate;
  translational error $\lVert t(E)\rVert$, rotational error the angle of $R(E)$. Pairs
  $(i, i+\Delta)$ in frames, or consecutive pairs $\Delta$ metres of path apart (evo's rule);
  `rpe_for_each`: the mean over *all* path sub-sequences of given lengths (evo's
  `rpe-for-each`).
- **Relation errors** (Kümmerle et al. 2009): for each ground-truth relation
  $\delta^*_{ab}$ between the poses at times $t_a, t_b$, $\varepsilon = \delta^{*-1}_{ab}
  (x_a^{-1} x_b)$; translational error $\lVert t(\varepsilon)\rVert$, rotational $|\angle
  R(\varepsilon)|$.

Pair selection and timestamp association are host-side (they fix sizes); the error kernels
are pure, jit/vmap/grad-able JAX functions — an ATE can be a training loss.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from .._linalg import safe_norm, safe_sqrt
from ..geometry import from_euler, rotation_angle
from ._trajectory import Trajectory, associate

ALIGNMENTS = ("se3", "sim3", "none")


class ErrorStatistics(eqx.Module):
    """Summary of a set of errors (evo's `stats.json` fields; `std` is the population std)."""

    rmse: Float[Array, ""]
    mean: Float[Array, ""]
    median: Float[Array, ""]
    std: Float[Array, ""]
    min: Float[Array, ""]
    max: Float[Array, ""]
    sse: Float[Array, ""]
    count: Int[Array, ""]

    def as_dict(self) -> dict[str, float]:
        return {k: (int(v) if k == "count" else float(v)) for k, v in vars(self).items()}


def error_statistics(
    errors: Float[ArrayLike, " N"], mask: Bool[ArrayLike, " N"] | None = None
) -> ErrorStatistics:
    """Statistics of the (masked) errors; an empty set gives zeros with `count == 0`.

    Raises:
        A runtime error (`eqx.error_if`) when an error inside the mask is not finite: mask
        out the missing ones.
    """
    e = jnp.asarray(errors)
    m = jnp.ones(e.shape, bool) if mask is None else jnp.asarray(mask, bool)
    e = eqx.error_if(e, jnp.any(m & ~jnp.isfinite(e)),
                     "error_statistics: an error inside the mask is not finite (mask it out)")
    n = jnp.sum(m, dtype=jnp.int32)
    nf = jnp.maximum(n, 1).astype(e.dtype)
    ez = jnp.where(m, e, 0.0)
    sse = jnp.sum(ez**2)
    mean = jnp.sum(ez) / nf
    var = jnp.sum(jnp.where(m, (e - mean) ** 2, 0.0)) / nf
    if e.shape[0] == 0:  # no errors at all (e.g. no relation inside a log excerpt)
        zero = jnp.zeros((), e.dtype)
        return ErrorStatistics(rmse=zero, mean=zero, median=zero, std=zero, min=zero, max=zero,
                               sse=zero, count=n)  # fmt: skip
    srt = jnp.sort(jnp.where(m, e, jnp.inf))
    lo = jnp.clip((n - 1) // 2, 0, e.shape[0] - 1)
    hi = jnp.clip(n // 2, 0, e.shape[0] - 1)
    median = jnp.where(n > 0, 0.5 * (srt[lo] + srt[hi]), 0.0)
    big = jnp.finfo(e.dtype).max
    empty = n == 0
    return ErrorStatistics(
        rmse=safe_sqrt(sse / nf),
        mean=mean,
        median=median,
        std=safe_sqrt(var),
        min=jnp.where(empty, 0.0, jnp.min(jnp.where(m, e, big))),
        max=jnp.where(empty, 0.0, jnp.max(jnp.where(m, e, -big))),
        sse=sse,
        count=n,
    )


def umeyama_alignment(
    source: Float[Array, "N 3"], target: Float[Array, "N 3"], *, with_scale: bool = False
) -> tuple[Float[Array, "3 3"], Float[Array, "3"], Float[Array, ""]]:
    """Least-squares `(R, t, s)` with `target ≈ s R source + t` (Umeyama 1991, reflection-safe)."""
    mu_s, mu_t = jnp.mean(source, 0), jnp.mean(target, 0)
    xs, xt = source - mu_s, target - mu_t
    cov = xt.T @ xs / source.shape[0]
    u, d, vt = jnp.linalg.svd(cov)
    sign = jnp.sign(jnp.linalg.det(u) * jnp.linalg.det(vt))
    sign = jnp.where(sign == 0, 1.0, sign)
    s_mat = jnp.diag(jnp.stack([jnp.ones_like(sign), jnp.ones_like(sign), sign]))
    rot = u @ s_mat @ vt
    if with_scale:
        var_s = jnp.mean(jnp.sum(xs**2, -1))
        scale = jnp.sum(d * jnp.diag(s_mat)) / var_s
    else:
        scale = jnp.ones((), cov.dtype)
    return rot, mu_t - scale * rot @ mu_s, scale


class ATEResult(eqx.Module):
    """Absolute trajectory error of an estimate against a reference.

    Attributes:
        errors: `(N,)` per-pose translational error after alignment.
        statistics: `ErrorStatistics` of `errors`.
        rotation, translation, scale: the alignment applied to the estimate.
        aligned_positions: `(N, 3)` the aligned estimate.
        estimate_index, reference_index: `(N,)` the associated poses.
    """

    errors: Float[Array, " N"]
    statistics: ErrorStatistics
    rotation: Float[Array, "3 3"]
    translation: Float[Array, "3"]
    scale: Float[Array, ""]
    aligned_positions: Float[Array, "N 3"]
    estimate_index: Int[Array, " N"]
    reference_index: Int[Array, " N"]


def absolute_errors(
    estimate_positions: Float[Array, "N 3"],
    reference_positions: Float[Array, "N 3"],
    *,
    alignment: str = "se3",
):
    """Kernel of `ate` on associated positions: `(errors, R, t, s, aligned)`."""
    if alignment not in ALIGNMENTS:
        raise ValueError(f"alignment must be one of {ALIGNMENTS}, got {alignment!r}")
    p, q = jnp.asarray(estimate_positions), jnp.asarray(reference_positions)
    if alignment == "none":
        rot, t, s = jnp.eye(3, dtype=p.dtype), jnp.zeros(3, p.dtype), jnp.ones((), p.dtype)
    else:
        rot, t, s = umeyama_alignment(p, q, with_scale=alignment == "sim3")
    aligned = s * p @ rot.T + t
    return safe_norm(aligned - q, axis=-1), rot, t, s, aligned


def _pair(estimate: Trajectory, reference: Trajectory, max_difference: float):
    if not isinstance(estimate, Trajectory) or not isinstance(reference, Trajectory):
        raise ValueError("estimate and reference must be jaxego.trajectory.Trajectory")
    _check_finite(estimate, "estimate")
    _check_finite(reference, "reference")
    if len(estimate) == len(reference) and np.allclose(
        np.asarray(estimate.timestamps), np.asarray(reference.timestamps), atol=max_difference
    ):
        idx = np.arange(len(estimate))
        return idx, idx
    return associate(estimate, reference, max_difference=max_difference)


def _check_finite(traj: Trajectory, name: str) -> None:
    for field in ("positions", "quaternions"):
        a = np.asarray(getattr(traj, field))
        if not np.all(np.isfinite(a)):
            raise ValueError(
                f"{name}.{field} contains NaN or inf (pose {np.argwhere(~np.isfinite(a))[0, 0]})"
            )


def ate(
    estimate: Trajectory,
    reference: Trajectory,
    *,
    alignment: str = "se3",
    max_difference: float = 0.01,
) -> ATEResult:
    """Absolute trajectory error (translation), evo's `evo_ape … -a` (`alignment="se3"`),
    `-as` (`"sim3"`) or unaligned (`"none"`).

    Trajectories of equal length and matching timestamps (KITTI) are paired index by index,
    others by nearest timestamp within `max_difference` seconds.
    """
    i, j = _pair(estimate, reference, max_difference)
    if len(i) < 3 and alignment != "none":
        raise ValueError(f"alignment needs at least 3 associated poses, got {len(i)}")
    errors, rot, t, s, aligned = absolute_errors(
        estimate.positions[i], reference.positions[j], alignment=alignment
    )
    return ATEResult(errors, error_statistics(errors), rot, t, s, aligned,
                     jnp.asarray(i), jnp.asarray(j))  # fmt: skip


def path_pairs(positions: Float[ArrayLike, "N 3"], delta: float) -> np.ndarray:
    """Evo's consecutive pairs `delta` metres of travelled path apart (host-side)."""
    p = np.asarray(positions, np.float64)
    steps = np.r_[0.0, np.linalg.norm(np.diff(p, axis=0), axis=1)]
    ids, run = [], 0.0
    for i, s in enumerate(steps):
        run += s
        if run >= delta:
            ids.append(i)
            run = 0.0
    return np.array(list(zip(ids, ids[1:])), dtype=np.int64).reshape(-1, 2)


def subsequence_pairs(positions: Float[ArrayLike, "N 3"], length: float, tol: float) -> np.ndarray:
    r"""All pairs $(i, j)$, $j > i$, a path sub-sequence of `length` ± `tol` metres apart.

    evo's `rpe-for-each --mode path` rule, host-side.

    For every start $i$ the end $j$ is the pose whose travelled path from $i$ is closest to
    `length` (ties to the earlier pose); the pair is kept when that path is within `tol` of
    `length`. $O(N \log N)$ by a binary search on the cumulative path.
    """
    p = np.asarray(positions, np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"positions must have shape (N, 3), got {p.shape}")
    if not (length > 0 and 0 <= tol < length):
        raise ValueError(f"need length > 0 and 0 <= tol < length, got {length}, {tol}")
    cum = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))]
    target = cum + length
    hi = np.clip(np.searchsorted(cum, target, side="left"), 0, len(cum) - 1)
    lo = np.clip(hi - 1, 0, len(cum) - 1)
    # the earliest pose with the same path length as `lo` (a standstill is a plateau)
    lo = np.searchsorted(cum, cum[lo], side="left")
    miss_lo, miss_hi = np.abs(cum[lo] - target), np.abs(cum[hi] - target)
    j = np.where(miss_lo <= miss_hi, lo, hi)
    start = np.arange(len(cum))
    keep = (j > start) & (np.abs(cum[j] - target) <= tol)
    return np.stack([start[keep], j[keep]], axis=-1).astype(np.int64).reshape(-1, 2)


def relative_errors(
    estimate: Float[Array, "N 4 4"],
    reference: Float[Array, "N 4 4"],
    pairs: Int[ArrayLike, "P 2"],
) -> tuple[Float[Array, " P"], Float[Array, " P"]]:
    r"""Kernel of `rpe`: translational and rotational (rad) error of
    $E = (Q_i^{-1}Q_j)^{-1}(P_i^{-1}P_j)$ for each pair.
    """
    pairs = jnp.asarray(pairs)

    def rel(m, i, j):
        return jnp.linalg.solve(m[i], m[j])

    def one(pr):
        e = jnp.linalg.solve(rel(reference, pr[0], pr[1]), rel(estimate, pr[0], pr[1]))
        return safe_norm(e[:3, 3]), rotation_angle(e[:3, :3])

    return jax.vmap(one)(pairs)


class RPEResult(eqx.Module):
    """Relative pose errors over index pairs (into the associated trajectories)."""

    pairs: Int[Array, "P 2"]
    translation_errors: Float[Array, " P"]
    rotation_errors: Float[Array, " P"]
    translation: ErrorStatistics
    rotation: ErrorStatistics


def rpe(
    estimate: Trajectory,
    reference: Trajectory,
    *,
    delta: float | int = 1,
    unit: str = "frames",
    all_pairs: bool = False,
    pairs_from: str = "estimate",
    max_difference: float = 0.01,
) -> RPEResult:
    """Relative pose error, as evo's `evo_rpe` (not aligned).

    Args:
        delta: pair distance, in frames (`unit="frames"`) or metres of path (`"meters"`).
        all_pairs: frames only — every `(i, i + delta)` instead of consecutive pairs.
        pairs_from: path pairs are chosen on the `"estimate"` (evo's default) or the
            `"reference"`.
    """
    if unit not in ("frames", "meters"):
        raise ValueError(f"unit must be 'frames' or 'meters', got {unit!r}")
    if pairs_from not in ("estimate", "reference"):
        raise ValueError(f"pairs_from must be 'estimate' or 'reference', got {pairs_from!r}")
    i, j = _pair(estimate, reference, max_difference)
    est, ref = estimate.take(i), reference.take(j)
    n = len(i)
    if unit == "frames":
        d = int(delta)
        if d < 1 or d != delta:
            raise ValueError(f"a frame delta must be a positive integer, got {delta!r}")
        starts = np.arange(0, n - d) if all_pairs else np.arange(0, n - d, d)
        pairs = np.stack([starts, starts + d], axis=-1)
    else:
        if all_pairs:
            raise ValueError("all_pairs is only supported for unit='frames'")
        pairs = path_pairs((est if pairs_from == "estimate" else ref).positions, float(delta))
    if len(pairs) == 0:
        raise ValueError(f"delta = {delta} {unit} gives no pose pairs over {n} poses")
    te, re = relative_errors(est.matrices(), ref.matrices(), pairs)
    return RPEResult(jnp.asarray(pairs), te, re, error_statistics(te), error_statistics(re))


class SubsequenceRPE(eqx.Module):
    """Mean relative pose errors of path sub-sequences, one entry per length.

    evo's `evo_rpe-for-each … --mode path`; rotations in radians.
    """

    lengths: Float[Array, " L"]
    mean_translation: Float[Array, " L"]
    mean_rotation: Float[Array, " L"]
    counts: Int[Array, " L"]


def rpe_for_each(
    estimate: Trajectory,
    reference: Trajectory,
    *,
    lengths=(10.0, 20.0, 30.0, 40.0, 50.0),
    rel_tol: float = 0.1,
    max_difference: float = 0.01,
) -> SubsequenceRPE:
    """Mean RPE (translation, and rotation in rad) over *all* path sub-sequences of each
    length ± `rel_tol` × length, the pairs chosen on the reference's path; not aligned.

    Raises:
        ValueError: a length that gives no sub-sequence (the trajectory is shorter).
    """
    lengths = tuple(float(x) for x in np.ravel(lengths))
    if not lengths:
        raise ValueError("lengths must name at least one sub-sequence length")
    i, j = _pair(estimate, reference, max_difference)
    est, ref = estimate.take(i), reference.take(j)
    m_est, m_ref = est.matrices(), ref.matrices()
    trans, rot, counts = [], [], []
    for length in lengths:
        pairs = subsequence_pairs(ref.positions, length, rel_tol * length)
        if len(pairs) == 0:
            raise ValueError(f"no {length} m path sub-sequence in a reference of {len(j)} poses")
        te, re = relative_errors(m_est, m_ref, pairs)
        trans.append(jnp.mean(te))
        rot.append(jnp.mean(re))
        counts.append(len(pairs))
    return SubsequenceRPE(jnp.asarray(lengths, m_est.dtype), jnp.stack(trans), jnp.stack(rot),
                          jnp.asarray(counts))  # fmt: skip


class RelationErrors(eqx.Module):
    """Errors of a trajectory on ground-truth relations (Kümmerle et al. 2009).

    Attributes:
        translation_errors: `(R,)` in the trajectory's length unit.
        rotation_errors: `(R,)` radians.
        matched: `(R,)` both ends of the relation were found in the trajectory.
        local: `(R,)` matched and `t2 - t1 ≤ local_max_dt`.
        translation, rotation: statistics over all matched relations.
        local_translation, local_rotation: statistics over the local ones.
    """

    translation_errors: Float[Array, " R"]
    rotation_errors: Float[Array, " R"]
    matched: Bool[Array, " R"]
    local: Bool[Array, " R"]
    translation: ErrorStatistics
    rotation: ErrorStatistics
    local_translation: ErrorStatistics
    local_rotation: ErrorStatistics


def relation_matrices(
    translations: Float[Array, "R 3"], rpy: Float[Array, "R 3"]
) -> Float[Array, "R 4 4"]:
    """Homogeneous matrices of relations given as translation and roll-pitch-yaw."""
    rot = jax.vmap(from_euler)(rpy[:, 0], rpy[:, 1], rpy[:, 2]).astype(translations.dtype)
    top = jnp.concatenate([rot, translations[:, :, None]], axis=-1)
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], top.dtype), (top.shape[0], 1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


def relation_errors(
    trajectory: Trajectory,
    relations,
    *,
    max_difference: float = 1e-3,
    local_max_dt: float = 5.0,
) -> RelationErrors:
    """Translational and rotational error of `trajectory` on each relation.

    Args:
        trajectory: the estimate (its timestamps must contain the relation times).
        relations: a `jaxego.io.Relations` (`t1, t2, translations, rpy`).
        max_difference: tolerance (s) to find a relation's timestamps in the trajectory.
        local_max_dt: relations with `t2 - t1` at most this (s) count as local.
    """
    if not isinstance(trajectory, Trajectory) or len(trajectory) < 2:
        raise ValueError("trajectory must be a jaxego.trajectory.Trajectory of at least 2 poses")
    try:
        n = len(relations.t1)
        shapes = tuple(np.shape(getattr(relations, f)) for f in ("t1", "t2", "translations", "rpy"))
    except AttributeError:
        raise ValueError(
            f"relations must be a jaxego.io.Relations, got {type(relations)}"
        ) from None
    if shapes != ((n,), (n,), (n, 3), (n, 3)):
        raise ValueError(f"relations need t1, t2 (R,) and translations, rpy (R, 3); got {shapes}")
    _check_finite(trajectory, "trajectory")
    ts = np.asarray(trajectory.timestamps, np.float64)
    order = np.argsort(ts)

    def find(t):
        t = np.asarray(t, np.float64)
        pos = np.clip(np.searchsorted(ts[order], t), 1, len(ts) - 1)
        left, right = order[pos - 1], order[pos]
        idx = np.where(np.abs(ts[left] - t) <= np.abs(ts[right] - t), left, right)
        return idx, np.abs(ts[idx] - t) <= max_difference

    ia, oka = find(relations.t1)
    ib, okb = find(relations.t2)
    matched = oka & okb
    mats = trajectory.matrices()
    est = jnp.linalg.solve(mats[ia], mats[ib])
    gt = relation_matrices(jnp.asarray(relations.translations, mats.dtype),
                           jnp.asarray(relations.rpy, mats.dtype))  # fmt: skip
    eps = jnp.linalg.solve(gt, est)
    te = safe_norm(eps[:, :3, 3], axis=-1)
    re = rotation_angle(eps[:, :3, :3])
    dt = np.abs(np.asarray(relations.t2, np.float64) - np.asarray(relations.t1, np.float64))
    local = matched & (dt <= local_max_dt)
    m, lo = jnp.asarray(matched), jnp.asarray(local)
    return RelationErrors(te, re, m, lo, error_statistics(te, m), error_statistics(re, m),
                          error_statistics(te, lo), error_statistics(re, lo))  # fmt: skip
