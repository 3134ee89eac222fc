r"""Paper A's Kalman filter over a window of the last k scans.

State $S_t = (X_t^{(b)}, X_{t-1}^{(b)}, \dots, X_{t-k+1}^{(b)}) \in \mathbb R^{3k}$: slot $i$ is
the pose of scan $t - i$ in the frame of the *basis* scan $b = t - k$, with covariance
$P_t$ ($3k \times 3k$). Each new scan brings $k + 1$ matches $p_{t,t-1-j}$, $j = 0..k$ (index
$j$ of the observation arrays is the match against scan $t - 1 - j$):

- **Transition** (basis change $t-k-1 \to t-k$, once the window is full):
  $X_{t-i}^{(t-k)} = \ominus X_{t-k}^{(t-k-1)} \oplus X_{t-i}^{(t-k-1)}$ and the new slot
  $X_t^{(t-k)} = \ominus X_{t-k}^{(t-k-1)} \oplus p_{t,t-k-1}$, covariance through the Jacobians
  (`jax.jacfwd`) with $\Sigma_{p_{t,t-k-1}}$ as process noise.
- **Update** with $p_{t,t-k}$ ($h = X_t$) and $p_{t,t-i}$ ($h = \ominus X_{t-i} \oplus X_t$),
  $i = 1..k-1$, block-diagonal noise of the match covariances (independent matches, as in the
  paper), wrapped angle innovations, Joseph form. Odometry can be fused as one more
  observation ($h = \ominus X_{t-1} \oplus X_t$).
- **Start-up.** The first scan is the basis and has no uncertainty. While fewer than $k + 1$
  scans exist the basis stays at scan 0, the new slot is initialised from the match against
  the basis and the others update it; with static shapes this is done with an `active` mask
  (inactive slots have zero mean, identity covariance and no cross-covariance), and equals a
  filter whose state grows (tested against one).
- **Correlated matches.** The paper treats the $k + 1$ matches as independent, but they share
  the current scan (its noise, its odometry-based priors) and overlapping previous scans, so
  fusing them as independent makes the covariance too small. `match_correlation` ρ models
  them as equicorrelated: each of the $m$ matches fused in a step has its covariance
  inflated by $1 + (m - 1)\rho$ — exact for the mean of $m$ equal-variance measurements with
  a common correlation ρ (whose variance is $\sigma^2 (1 + (m-1)\rho) / m$), an
  approximation here. Without odometry fusion a constant inflation leaves the mean
  unchanged; ρ is chosen by `experiments.calibrate_match_correlation`.
- **Consistency without ground truth.** Each step reports the normalised innovation squared
  $\nu^T S^{-1} \nu$ of its update and its degrees of freedom (3 per fused observation; the
  match that initialises the new slot is the prediction, not an innovation). For a
  consistent filter it is $\chi^2$ distributed, so $\sum \mathrm{NIS} / \sum \mathrm{dof}
  \approx 1$ over a run; larger means the match covariances are too small. With it comes the
  Gaussian log-likelihood $\log \mathcal N(\nu; 0, S)$, whose sum over a run is the
  marginal likelihood of the matches: a ground-truth-free loss for tuning the covariance
  parameters (`match_covariance_scales`) by gradient descent.
- **Heavy tails (beyond the paper).** `robust_dof` replaces the Gaussian update by an
  iteratively reweighted one under a Student-t model of each observation, so that a match
  far outside its covariance moves the window less (`_robust.py` fits the model to a run's
  own innovations). The reported NIS, log-likelihood and per-observation NIS are those of
  the stated covariances either way; `observation_weights` gives the weights.
- **Failed matches** (`valid = False`) are skipped; when the match that initialises the new slot
  failed, the odometry prediction $X_{t-1} \oplus u_t$ (covariance through the Jacobians plus the
  odometry's) takes its place. Outputs say which observations were used.

Observation models (`observation_model`, static): `"se2"` (default) is the exact EKF above;
`"linear"` is our reading of the paper's linear $I/0$ observation matrix (its eq. 4 is lost in
the OCR): every match is first composed into an observation of the current slot,
$\tilde p = \hat X_{t-i} \oplus p_{t,t-i}$ (covariance rotated by the composition's Jacobian),
so that $H = [I\ 0 \cdots 0]$ for all of them.

References:
    Paper A, §II, eqs. 1–5, Fig. 2.
"""

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from .._angles import wrap_angle
from .._compiled import compiled
from .._linalg import is_psd3, symmetrize
from .._results import RESULTS
from ..geometry import se2_between, se2_compose
from ._settings import FilterSettings


class WindowState(eqx.Module):
    """Filter state after scan `num_scans - 1`.

    Attributes:
        poses: `(k, 3)` slot i = pose of scan t-i in the basis frame (zeros where inactive).
        covariance: `(3k, 3k)`.
        active: `(k,)` bool.
        basis_pose: global pose of the basis scan (frame of scan 0).
        basis_covariance: its `(3, 3)` covariance (accumulated as slots leave the window;
            treated as independent of the window).
        num_scans: scans seen so far.
    """

    poses: Float[Array, "k 3"]
    covariance: Float[Array, "state state"]
    active: Bool[Array, " k"]
    basis_pose: Float[Array, "3"]
    basis_covariance: Float[Array, "3 3"]
    num_scans: Int[Array, ""]


class WindowStep(eqx.Module):
    """Per-step outputs (stacked over steps by `window_filter`)."""

    ego_motion: Float[Array, "3"]  # X_t^{(t-1)}
    ego_covariance: Float[Array, "3 3"]
    window_ego_motions: Float[Array, "k 3"]  # i: X_{t-i}^{(t-i-1)} (revised), masked
    window_ego_covariances: Float[Array, "k 3 3"]
    window_active: Bool[Array, " k"]
    pose: Float[Array, "3"]  # global pose of scan t (frame of scan 0)
    pose_covariance: Float[Array, "3 3"]
    used: Bool[Array, " k2"]  # (k + 2,): which of the k + 1 matches, and the odometry, were used
    initialised_from_odometry: Bool[Array, ""]
    innovation_nis: Float[Array, ""]  # ν^T S^{-1} ν of the step's update (0 without one)
    innovation_dof: Int[Array, ""]  # its degrees of freedom: 3 × the observations fused
    innovation_log_likelihood: Float[Array, ""]  # log N(ν; 0, S) (0 without an update)
    # per observation (k + 1: the matches against scans t-1 … t-k, then the odometry):
    observation_nis: Float[Array, " k1"]  # ν_iᵀ S_ii⁻¹ ν_i with the stated covariances (0 unused)
    observation_weights: Float[Array, " k1"]  # robust weights (ones without `robust_dof`)


def init_window(k: int, dtype=None) -> WindowState:
    """State after the first scan: nothing in the window, the basis is scan 0 (exact)."""
    dtype = dtype or jnp.result_type(float)
    return WindowState(
        poses=jnp.zeros((k, 3), dtype),
        covariance=jnp.eye(3 * k, dtype=dtype),
        active=jnp.zeros((k,), bool),
        basis_pose=jnp.zeros((3,), dtype),
        basis_covariance=jnp.zeros((3, 3), dtype),
        num_scans=jnp.ones((), jnp.int32),
    )


def _blocks(x, k):
    return x.reshape(k, 3)


def _wrap3(v):
    return v.at[..., 2].set(wrap_angle(v[..., 2]))


def _masked_cov(cov, active):
    """Zero the rows/columns of inactive slots and put identity on their diagonal blocks."""
    m = jnp.repeat(active, 3).astype(cov.dtype)
    keep = m[:, None] * m[None, :]
    return cov * keep + jnp.diag(1.0 - m)


def window_step(
    state: WindowState,
    match_means: Float[Array, "k1 3"],
    match_covariances: Float[Array, "k1 3 3"],
    match_valid: Bool[Array, " k1"],
    odometry: Float[Array, "3"],
    odometry_covariance: Float[Array, "3 3"],
    settings: FilterSettings = FilterSettings(),
) -> tuple[WindowState, WindowStep]:
    """One filter step for a new scan (see the module docstring).

    Args:
        state: state after the previous scan.
        match_means: `(k + 1, 3)` match j = pose of the new scan in the frame of scan t-1-j.
        match_covariances: `(k + 1, 3, 3)`.
        match_valid: `(k + 1,)` which matches exist and succeeded.
        odometry: motion from scan t-1 to scan t in frame t-1.
        odometry_covariance: its covariance.
        settings: the update's `FilterSettings` (the paper's Gaussian update with
            independent matches by default). With `robust_dof`, each observation's
            covariance is divided by its weight (ν + 3) / (ν + d_i / c), with d_i its
            normalised innovation squared under the stated covariances — the statistic that
            `fit_innovation_t` fits ν and c to; more `robust_iterations` recompute d_i from
            the reweighted S (iteratively reweighted least squares).

    Returns:
        `(new_state, step_outputs)`.
    """
    k = state.poses.shape[0]
    n = jnp.sum(state.active)  # active slots before the step
    match_covariances = _fused_covariances(match_covariances, match_valid, n, settings)
    # the observation that initialises the new slot: the match against the old basis
    # (scan t-1-n), or the odometry prediction when that match is missing
    basis_index = jnp.minimum(n, k)
    basis_ok = match_valid[basis_index]
    cov_old = _masked_cov(state.covariance, state.active)  # the window before the step
    pred, pred_cov, active = _predict(state, cov_old, match_means[basis_index],
                                      match_covariances[basis_index], basis_ok, odometry,
                                      odometry_covariance)  # fmt: skip
    update = _update(state, pred, pred_cov, active, match_means, match_covariances, match_valid,
                     odometry, odometry_covariance, settings)  # fmt: skip
    basis_pose, basis_cov = _retire(state, cov_old)
    poses = _blocks(update.mean, k)
    new_state = WindowState(poses, update.covariance, active, basis_pose, basis_cov,
                            state.num_scans + 1)  # fmt: skip
    return new_state, _outputs(new_state, update, basis_index, basis_ok, n == k)


def _fused_covariances(match_covariances, match_valid, n, settings):
    """The match covariances as fused: times the per-lag scales, and each of the m matches
    fused in the step inflated by 1 + (m − 1)ρ (equicorrelated matches)."""
    k1 = match_covariances.shape[0]
    dtype = match_covariances.dtype
    if settings.match_covariance_scales is not None:
        scales = jnp.asarray(settings.match_covariance_scales, dtype)
        if scales.shape != (k1,):
            raise ValueError(f"match_covariance_scales must be ({k1},), got {scales.shape}")
        match_covariances = match_covariances * scales[:, None, None]
    num_fused = jnp.sum(match_valid & (jnp.arange(k1) <= n))
    extra = jnp.maximum(num_fused - 1, 0).astype(dtype)
    return match_covariances * (1.0 + jnp.asarray(settings.match_correlation, dtype) * extra)


def _predict(state, cov_old, z_b, r_b, ok_b, odometry, odometry_covariance):
    """The transition: the window re-expressed in the new basis once full, the new slot from
    the basis match `z_b` (or the odometry), covariance through the Jacobians. Returns the
    predicted flat mean `(3k,)`, covariance `(3k, 3k)` and the new `active` mask."""
    k = state.poses.shape[0]
    dtype = state.poses.dtype
    full = jnp.sum(state.active) == k
    zero3 = jnp.zeros((3,), dtype)

    def transition(flat, z, u):
        s = _blocks(flat, k)
        base = jnp.where(full, s[k - 1], zero3)
        prev = jnp.where(state.active[0], s[0], zero3)
        init = jnp.where(ok_b, z, se2_compose(prev, u))
        new0 = se2_between(base, init)
        shifted = se2_between(base[None], s[: k - 1])
        return jnp.concatenate([new0[None], shifted]).reshape(-1)

    flat = state.poses.reshape(-1)
    pred = transition(flat, z_b, odometry)
    j_s = jax.jacfwd(transition, argnums=0)(flat, z_b, odometry)
    j_z = jax.jacfwd(transition, argnums=1)(flat, z_b, odometry)
    j_u = jax.jacfwd(transition, argnums=2)(flat, z_b, odometry)
    q = jnp.where(ok_b, 1.0, 0.0) * (j_z @ r_b @ j_z.T)
    q = q + jnp.where(ok_b, 0.0, 1.0) * (j_u @ odometry_covariance @ j_u.T)
    active = jnp.concatenate([jnp.ones((1,), bool), state.active[:-1]])
    pred_cov = _masked_cov(symmetrize(j_s @ cov_old @ j_s.T + q), active)
    pred = jnp.where(jnp.repeat(active, 3), pred, 0.0)
    return pred, pred_cov, active


class _Update(NamedTuple):
    mean: Float[Array, " state"]
    covariance: Float[Array, "state state"]
    used: Bool[Array, " k1"]
    nis: Float[Array, ""]
    dof: Int[Array, ""]
    log_likelihood: Float[Array, ""]
    block_nis: Float[Array, " k1"]
    weights: Float[Array, " k1"]


def _update(state, pred, pred_cov, active, match_means, match_covariances, match_valid,
            odometry, odometry_covariance, settings) -> _Update:  # fmt: skip
    """The update: match j = 0..k-2 against slot j+1 (relative), match k-1 against the new
    basis (direct, only when the basis changed), odometry against slot 1 (or the basis);
    Joseph form, with the Student-t reweighting of `_robust_weights` when asked."""
    k = state.poses.shape[0]
    dtype = state.poses.dtype
    zero3 = jnp.zeros((3,), dtype)
    full = jnp.sum(state.active) == k
    rel_valid = active[1:] & match_valid[: k - 1]
    direct_valid = full & match_valid[k - 1]
    odo_prev_is_basis = ~active[1] if k > 1 else jnp.asarray(True)

    def observe(flat_state):
        s = _blocks(flat_state, k)
        rel = se2_between(s[1:], s[0][None]) if k > 1 else jnp.zeros((0, 3), dtype)
        prev = s[1] if k > 1 else zero3
        odo_h = jnp.where(odo_prev_is_basis, s[0], se2_between(prev, s[0]))
        return jnp.concatenate([rel, s[0][None], odo_h[None]])  # (k + 1, 3)

    z_rel = match_means[: k - 1]
    r_rel = match_covariances[: k - 1]
    if settings.observation_model == "linear":
        # compose each relative match into an observation of slot 0 (H = [I 0 ... 0])
        slots = _blocks(pred, k)[1:]
        comp = jax.vmap(se2_compose)(slots, z_rel)
        jp = jax.vmap(jax.jacfwd(se2_compose, argnums=1))(slots, z_rel)
        z_rel = comp
        r_rel = jnp.einsum("nij,njk,nlk->nil", jp, r_rel, jp)

        def observe(flat_state):  # noqa: F811 — the linear variant's observation function
            s = _blocks(flat_state, k)
            prev = s[1] if k > 1 else zero3
            odo_h = jnp.where(odo_prev_is_basis, s[0], se2_between(prev, s[0]))
            return jnp.concatenate([jnp.repeat(s[0][None], k - 1, 0), s[0][None], odo_h[None]])

    z = jnp.concatenate([z_rel, match_means[k - 1][None], odometry[None]])
    r = jnp.concatenate([r_rel, match_covariances[k - 1][None], odometry_covariance[None]])
    used = jnp.concatenate(
        [rel_valid, direct_valid[None], jnp.asarray([settings.fuse_odometry]) & active[:1]]
    )
    h = observe(pred)
    jac = jax.jacfwd(observe)(pred).reshape(3 * (k + 1), 3 * k)
    mask = jnp.repeat(used, 3).astype(dtype)
    innovation = _wrap3(z - h).reshape(-1) * mask
    jac = jac * mask[:, None]
    hph = jac @ pred_cov @ jac.T
    eye_blocks = jnp.broadcast_to(jnp.eye(3, dtype=dtype), (k + 1, 3, 3))
    r = jnp.where(used[:, None, None], r, eye_blocks)  # unused blocks never reach S
    blocks = innovation.reshape(k + 1, 3)

    def solve_update(r_blocks):
        """S for these observation covariances, factorised once for the gain P Hᵀ S⁻¹, the
        normalised innovation squared and log det S (masked rows: zero innovation, unit S)."""
        r_big = jax.scipy.linalg.block_diag(*[r_blocks[i] for i in range(k + 1)])
        r_big = r_big * (mask[:, None] * mask[None, :]) + jnp.diag(1.0 - mask)
        s_cov = symmetrize(hph + r_big)
        factor = jax.scipy.linalg.cho_factor(s_cov, lower=True)
        solved = jax.scipy.linalg.cho_solve(
            factor, jnp.concatenate([jac @ pred_cov, innovation[:, None]], axis=1)
        )
        s_blocks = jnp.stack([s_cov[3 * i : 3 * i + 3, 3 * i : 3 * i + 3] for i in range(k + 1)])
        whitened = jnp.linalg.solve(s_blocks, blocks[..., None])[..., 0]
        block_nis = jnp.einsum("ni,ni->n", blocks, whitened)
        log_det = 2.0 * jnp.sum(jnp.log(jnp.diagonal(factor[0])))
        return r_big, solved[:, :-1].T, innovation @ solved[:, -1], block_nis, log_det

    # the stated covariances: χ²(3 × observations) for a consistent filter
    r_big, gain, nis, block_nis, log_det = solve_update(r)
    dof = 3 * jnp.sum(used).astype(jnp.int32)
    log_likelihood = -0.5 * (nis + log_det + dof.astype(dtype) * jnp.log(2.0 * jnp.pi))
    weights = jnp.ones((k + 1,), dtype)
    if settings.robust_dof is not None:
        weights, r_big, gain = _robust_weights(solve_update, r, used, block_nis, settings)
    mean = pred + gain @ innovation
    mean = _wrap3(_blocks(mean, k)).reshape(-1)
    ikh = jnp.eye(3 * k, dtype=dtype) - gain @ jac
    cov = symmetrize(ikh @ pred_cov @ ikh.T + gain @ r_big @ gain.T)
    cov = _masked_cov(cov, active)
    mean = jnp.where(jnp.repeat(active, 3), mean, 0.0)
    return _Update(mean, cov, used, nis, dof, log_likelihood, block_nis, weights)


def _robust_weights(solve_update, r, used, block_nis, settings):
    """The Student-t weights of the observations' normalised innovations, `robust_iterations`
    passes (each recomputes them from the reweighted S), and the reweighted `(R, gain)`."""
    dtype = r.dtype
    nu_t = jnp.asarray(settings.robust_dof, dtype)
    c_t = jnp.asarray(settings.robust_scale, dtype)
    d = block_nis
    for _ in range(settings.robust_iterations):
        # (ν + 3) / (ν + d / c), written so that ν = ∞ gives exactly 1 (the Gaussian)
        weights = jnp.where(used, 1.0 / (1.0 + (d / c_t - 3.0) / (nu_t + 3.0)), 1.0)
        r_big, gain, _, d, _ = solve_update(r / weights[:, None, None])
    return weights, r_big, gain


def _retire(state, cov_old):
    """The basis leaving the window once it is full: its global pose is final. Returns the
    new basis pose and covariance (unchanged while the window fills)."""
    k = state.poses.shape[0]
    full = jnp.sum(state.active) == k
    leaving = state.poses[k - 1]
    g_new = se2_compose(state.basis_pose, leaving)
    j1 = jax.jacfwd(se2_compose, argnums=0)(state.basis_pose, leaving)
    j2 = jax.jacfwd(se2_compose, argnums=1)(state.basis_pose, leaving)
    p_leave = cov_old[3 * (k - 1) :, 3 * (k - 1) :]
    g_cov_new = symmetrize(j1 @ state.basis_covariance @ j1.T + j2 @ p_leave @ j2.T)
    return (jnp.where(full, g_new, state.basis_pose),
            jnp.where(full, g_cov_new, state.basis_covariance))  # fmt: skip


def _outputs(new_state, update, basis_index, basis_ok, full) -> WindowStep:
    """The step's outputs: the ego-motions of every slot (revised) with covariances, the
    global pose of the new scan, what was used and the innovation statistics."""
    k = new_state.poses.shape[0]
    dtype = new_state.poses.dtype
    zero3 = jnp.zeros((3,), dtype)
    active, cov, poses = new_state.active, new_state.covariance, new_state.poses
    basis_pose, basis_cov = new_state.basis_pose, new_state.basis_covariance

    def egos(flat_state):
        s = _blocks(flat_state, k)
        # the predecessor of slot i is slot i+1 when active, otherwise the basis (identity)
        parents = jnp.concatenate([s[1:], zero3[None]])
        parents = jnp.where(_parent_active(active)[:, None], parents, 0.0)
        return se2_between(parents, s)

    mean = poses.reshape(-1)
    e = egos(mean)
    je = jax.jacfwd(egos)(mean).reshape(k, 3, 3 * k)
    e_cov = jnp.einsum("aip,pq,ajq->aij", je, cov, je)
    glob = se2_compose(basis_pose, poses[0])
    jg1 = jax.jacfwd(se2_compose, argnums=0)(basis_pose, poses[0])
    jg2 = jax.jacfwd(se2_compose, argnums=1)(basis_pose, poses[0])
    glob_cov = symmetrize(jg1 @ basis_cov @ jg1.T + jg2 @ cov[:3, :3] @ jg2.T)
    return WindowStep(
        ego_motion=e[0],
        ego_covariance=symmetrize(e_cov[0]),
        window_ego_motions=jnp.where(active[:, None], e, 0.0),
        window_ego_covariances=jnp.where(active[:, None, None], e_cov, 0.0),
        window_active=active,
        pose=glob,
        pose_covariance=glob_cov,
        used=jnp.concatenate([update.used[:k] | ((jnp.arange(k) == basis_index) & basis_ok),
                              (full & basis_ok)[None], update.used[k:]]),
        initialised_from_odometry=~basis_ok,
        innovation_nis=update.nis,
        innovation_dof=update.dof,
        innovation_log_likelihood=update.log_likelihood,
        observation_nis=update.block_nis,
        observation_weights=update.weights,
    )


class InnovationConsistency(NamedTuple):
    """Summary of a run's normalised innovations (see `innovation_consistency`).

    Attributes:
        ratio: Σ NIS / Σ dof (1 for a consistent filter; sensitive to a few outliers).
        median_probability: median over the updates of the χ² CDF of each NIS at its dof
            (0.5 for a consistent filter; below 0.5: the typical update is better than its
            covariance says).
        fraction_beyond_99: fraction of the updates beyond their χ² 99 % quantile (0.01).
        num_updates: updates with at least one fused observation.
    """

    ratio: float
    median_probability: float
    fraction_beyond_99: float
    num_updates: int


def innovation_consistency(nis: ArrayLike, dof: ArrayLike) -> InnovationConsistency:
    """Ground-truth-free consistency of a filter run from its per-step `innovation_nis` and
    `innovation_dof` (host-side NumPy; steps with dof 0 are left out).

    With consistent match covariances every NIS is χ²(dof): the ratio is ≈ 1, the CDF values
    are uniform (median 0.5, 1 % beyond 0.99). Heavy-tailed match errors show as a median
    near or below 0.5 together with many updates beyond the 99 % quantile — a mixture that
    no single covariance scale describes.
    """
    nis, dof = np.asarray(nis, np.float64), np.asarray(dof)
    if nis.shape != dof.shape:
        raise ValueError(f"nis and dof must have one shape, got {nis.shape} and {dof.shape}")
    keep = dof > 0
    if not np.any(keep):
        return InnovationConsistency(float("nan"), float("nan"), float("nan"), 0)
    nis, dof = nis[keep], dof[keep].astype(np.float64)
    prob = np.asarray(jax.scipy.special.gammainc(dof / 2.0, np.maximum(nis, 0.0) / 2.0))
    return InnovationConsistency(float(nis.sum() / dof.sum()), float(np.median(prob)),
                                 float(np.mean(prob > 0.99)), int(keep.sum()))  # fmt: skip


def _parent_active(active: Bool[Array, " k"]) -> Bool[Array, " k"]:
    """Whether slot i's predecessor is slot i+1 (active) — otherwise it is the basis."""
    return jnp.concatenate([active[1:], jnp.zeros((1,), bool)])


class WindowFilterSolution(eqx.Module):
    """Per-scan outputs of `window_filter` (leading axis: scan, `T`; row 0 is the first scan,
    the identity with zero covariance); `result` is the run's `RESULTS` code (`invalid_prior`
    when `throw=False` replaced bad input)."""

    ego_motions: Float[Array, "T 3"]
    ego_covariances: Float[Array, "T 3 3"]
    window_ego_motions: Float[Array, "T k 3"]
    window_ego_covariances: Float[Array, "T k 3 3"]
    window_active: Bool[Array, "T k"]
    poses: Float[Array, "T 3"]
    covariances: Float[Array, "T 3 3"]
    used: Bool[Array, "T k2"]
    initialised_from_odometry: Bool[Array, " T"]
    innovation_nis: Float[Array, " T"]
    innovation_dof: Int[Array, " T"]
    innovation_log_likelihood: Float[Array, " T"]
    observation_nis: Float[Array, "T k1"]
    observation_weights: Float[Array, "T k1"]
    final_state: WindowState
    result: RESULTS


def check_motion_inputs(match_means, match_covariances, match_valid, odometry, odometry_cov):
    """Value checks at the boundary (`eqx.error_if`): valid matches and the odometry must be
    finite with symmetric PSD covariances (row 0 of the odometry is not used)."""
    finite = lambda x, axes: jnp.all(jnp.isfinite(x), axis=axes)
    bad_match = match_valid & ~(
        finite(match_means, -1) & finite(match_covariances, (-1, -2)) & is_psd3(match_covariances)
    )
    bad_odo = ~(finite(odometry, -1) & finite(odometry_cov, (-1, -2)) & is_psd3(odometry_cov))
    match_means = eqx.error_if(
        match_means, jnp.any(bad_match), "a valid match has a non-finite mean or a covariance "
        "that is not finite, symmetric and PSD"
    )  # fmt: skip
    odometry = eqx.error_if(
        odometry, jnp.any(bad_odo[1:]), "odometry or odometry_cov is not finite, or a covariance "
        "is not symmetric PSD"
    )  # fmt: skip
    return match_means, odometry


def flag_motion_inputs(match_means, match_covariances, match_valid, odometry, odometry_cov):
    """`check_motion_inputs` without raising: valid matches that are not finite or PSD are
    marked invalid, odometry steps that are not are replaced by a zero motion with the median
    good covariance. Returns the sanitised inputs and `RESULTS.invalid_prior` (or
    `successful` when nothing was replaced)."""
    finite = lambda x, axes: jnp.all(jnp.isfinite(x), axis=axes)  # noqa: E731
    good_match = finite(match_means, -1) & finite(match_covariances, (-1, -2)) & is_psd3(
        match_covariances)
    bad_match = match_valid & ~good_match
    good_odo = finite(odometry, -1) & finite(odometry_cov, (-1, -2)) & is_psd3(odometry_cov)
    good_odo = good_odo.at[0].set(True)
    eye = jnp.eye(3, dtype=odometry.dtype)
    typical = jnp.nanmedian(jnp.where(good_odo[:, None, None], odometry_cov, jnp.nan)[1:], axis=0)
    typical = jnp.where(jnp.all(jnp.isfinite(typical)) & is_psd3(typical), typical, eye)
    match_means = jnp.where(good_match[..., None], match_means, 0.0)
    match_covariances = jnp.where(good_match[..., None, None], match_covariances, eye)
    odometry = jnp.where(good_odo[:, None], odometry, 0.0)
    odometry_cov = jnp.where(good_odo[:, None, None], odometry_cov, typical)
    clean = ~jnp.any(bad_match) & jnp.all(good_odo)
    result = RESULTS.where(clean, RESULTS.successful, RESULTS.invalid_prior)
    return match_means, match_covariances, match_valid & good_match, odometry, odometry_cov, result


def _zeroed_where(flag, tree):
    """`tree` with its non-finite floats zeroed where `flag` (a flagged, finite result)."""
    def fix(a):
        if not jnp.issubdtype(a.dtype, jnp.inexact):
            return a
        return jnp.where(flag, jnp.nan_to_num(a, nan=0.0, posinf=0.0, neginf=0.0), a)

    return jax.tree_util.tree_map(fix, tree)


@compiled
def window_filter(
    match_means: Float[Array, "T k1 3"],
    match_covariances: Float[Array, "T k1 3 3"],
    match_valid: Bool[Array, "T k1"],
    odometry: Float[Array, "T 3"],
    odometry_covariances: Float[Array, "T 3 3"],
    *,
    k: int,
    settings: FilterSettings = FilterSettings(),
    throw: bool = True,
) -> WindowFilterSolution:
    """Run the window filter over given matches (one `lax.scan`).

    Args:
        match_means: `(T, k + 1, 3)`; row t, entry j = match of scan t against scan t-1-j
            (row 0 and matches before scan 0 are ignored).
        match_covariances: `(T, k + 1, 3, 3)`.
        match_valid: `(T, k + 1)`.
        odometry: `(T, 3)` motion from scan t-1 to t in frame t-1 (row 0 unused).
        odometry_covariances: `(T, 3, 3)`.
        k: static window size (≥ 1).
        settings: the update's `FilterSettings`; its numbers are checked (ρ ∈ [0, 1),
            positive finite covariance scales of shape `(k + 1,)`, ν ∈ (0, ∞], c > 0).
        throw: `False` under `vmap`ped studies: a valid match or an odometry step that is
            not finite or not PSD is left out (the match) or replaced by a zero motion with
            the median covariance (the odometry), and `result` is `invalid_prior`; an
            estimate that overflows the dtype is zeroed and flagged `numerical_overflow`.

    Returns:
        `WindowFilterSolution`.
    """
    if not isinstance(k, int) or k < 1:
        raise ValueError(f"window size k must be a positive int, got {k!r}")
    t_steps = match_means.shape[0]
    want = {
        "match_means": (t_steps, k + 1, 3),
        "match_covariances": (t_steps, k + 1, 3, 3),
        "match_valid": (t_steps, k + 1),
        "odometry": (t_steps, 3),
        "odometry_covariances": (t_steps, 3, 3),
    }
    got = dict(match_means=match_means, match_covariances=match_covariances,
               match_valid=match_valid, odometry=odometry,
               odometry_covariances=odometry_covariances)  # fmt: skip
    for name, shape in want.items():
        if got[name].shape != shape:
            raise ValueError(f"{name} must have shape {shape}, got {got[name].shape}")
        if name != "match_valid" and not jnp.issubdtype(got[name].dtype, jnp.floating):
            raise ValueError(f"{name} must be floating point, got {got[name].dtype}")
    if got["match_valid"].dtype != jnp.bool_:
        raise ValueError(f"match_valid must be bool, got {got['match_valid'].dtype}")
    if t_steps < 1:
        raise ValueError("window_filter needs at least one scan (T ≥ 1), got T = 0")
    if throw:
        match_means, odometry = check_motion_inputs(
            match_means, match_covariances, match_valid, odometry, odometry_covariances
        )
        result = RESULTS.successful
    else:
        match_means, match_covariances, match_valid, odometry, odometry_covariances, result = (
            flag_motion_inputs(match_means, match_covariances, match_valid, odometry,
                               odometry_covariances))  # fmt: skip
    if not isinstance(settings, FilterSettings):
        raise ValueError(f"settings must be a FilterSettings, got {type(settings).__name__}")
    settings = settings.checked(k)
    dtype = match_means.dtype
    state0 = init_window(k, dtype)
    # matches against scans before scan 0 do not exist
    t_idx = jnp.arange(t_steps)[:, None]
    exists = (t_idx - 1 - jnp.arange(k + 1)[None, :]) >= 0
    valid = match_valid & exists

    def body(state, xs):
        mm, mc, mv, u, uc = xs
        return window_step(state, mm, mc, mv, u, uc, settings)

    xs = (match_means[1:], match_covariances[1:], valid[1:], odometry[1:], odometry_covariances[1:])
    final, outs = jax.lax.scan(body, state0, xs)
    # row 0: the first scan (identity, exact)
    probe = jax.eval_shape(
        lambda: window_step(state0, match_means[0], match_covariances[0], valid[0],
                            odometry[0], odometry_covariances[0])[1]
    )  # fmt: skip
    first = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), probe)
    outs = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a[None], b]), first, outs)
    # finite inputs far beyond the dtype's range overflow: said, not returned as NaN
    overflow = ~(jnp.all(jnp.isfinite(outs.pose)) & jnp.all(jnp.isfinite(outs.pose_covariance)))
    if throw:
        outs = eqx.error_if(outs, overflow, "window_filter: the estimate left the "
                            "floating-point range (inputs too large for the dtype)")  # fmt: skip
    else:
        result = RESULTS.where(overflow, RESULTS.numerical_overflow, result)
        outs, final = _zeroed_where(overflow, outs), _zeroed_where(overflow, final)
    return WindowFilterSolution(
        ego_motions=outs.ego_motion,
        ego_covariances=outs.ego_covariance,
        window_ego_motions=outs.window_ego_motions,
        window_ego_covariances=outs.window_ego_covariances,
        window_active=outs.window_active,
        poses=outs.pose,
        covariances=outs.pose_covariance,
        used=outs.used,
        initialised_from_odometry=outs.initialised_from_odometry,
        innovation_nis=outs.innovation_nis,
        innovation_dof=outs.innovation_dof,
        innovation_log_likelihood=outs.innovation_log_likelihood,
        observation_nis=outs.observation_nis,
        observation_weights=outs.observation_weights,
        final_state=final,
        result=result,
    )
