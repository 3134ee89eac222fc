"""Paper B's Monte Carlo study (§V.A, Figs. 1–3), one vmapped kernel for all configurations."""

import functools
import math
import time
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from jax.sharding import Mesh
from jaxtyping import Array, Float, Int, PRNGKeyArray, Shaped

from .._linalg import psd_solve
from .._results import RESULTS, result_index
from .._sharding import gather, map_trials_sharded, replicated
from ..geometry import from_euler, so3_log
from ..registration import register, register_pixels, registration_crlb
from ..sensors import StereoCamera, bumblebee
from ..sim import simulate_stereo_pair
from ._concurrency import check_workers, run_concurrently

#: (label, objective, solver) of every method in the study; "pixels" is the image-space ML.
REGISTRATION_METHODS: tuple[tuple[str, str, str], ...] = (
    ("euclidean", "euclidean", "closed_form"),
    ("mahalanobis (paper GN)", "mahalanobis", "paper"),
    ("ml (paper GN)", "ml", "paper"),
    ("mahalanobis (joint)", "mahalanobis", "joint"),
    ("ml (joint)", "ml", "joint"),
    ("ml (image space)", "ml", "pixels"),
)

#: Paper B's simulated motion: translation (100, 120, 500) mm, rotation (1, 1, 5)° Euler.
PAPER_B_TRANSLATION_MM = (100.0, 120.0, 500.0)
PAPER_B_EULER_DEG = (1.0, 1.0, 5.0)


class TrialMetrics(eqx.Module):
    """Per-method metrics of one trial (leading axis: method)."""

    translation_error: Float[Array, "num_methods"]  # |T̂ - T|, mm
    rotation_error: Float[Array, "num_methods"]  # geodesic angle of R̂ Rᵀ, degrees
    residual: Float[Array, "num_methods"]  # RMS 3D residual, mm
    squared_error: Float[Array, "num_methods 6"]  # (δT, δω)² per coordinate
    nees: Float[Array, "num_methods"]  # eᵀ Σ̂⁻¹ e, 6 dof
    result: Int[Array, "num_methods"]  # RESULTS code index
    crlb_diagonal: Float[Array, "6"]  # CRLB diagonal at the truth
    num_valid: Int[Array, ""]


def paper_b_motion(dtype=jnp.float64) -> tuple[Float[Array, "3 3"], Float[Array, "3"]]:
    """Paper B's true motion `(R, T)`."""
    roll, pitch, yaw = (math.radians(a) for a in PAPER_B_EULER_DEG)
    return from_euler(roll, pitch, yaw).astype(dtype), jnp.asarray(PAPER_B_TRANSLATION_MM, dtype)


def registration_trial(
    key: PRNGKeyArray,
    num_points: Int[Array, ""] | int,
    pixel_variance: Float[Array, ""] | float,
    *,
    camera: StereoCamera,
    rotation: Float[Array, "3 3"],
    translation: Float[Array, "3"],
    max_points: int,
    depth_range: tuple[float, float] = (600.0, 6000.0),
    methods: Sequence[tuple[str, str, str]] = REGISTRATION_METHODS,
) -> TrialMetrics:
    """Simulate one frame pair and register it with every method (`throw=False`)."""
    s = simulate_stereo_pair(
        key,
        camera,
        rotation,
        translation,
        num_points,
        pixel_variance,
        max_points=max_points,
        depth_range=depth_range,
    )
    metrics = []
    solutions = {}
    for _, objective, solver in methods:
        if solver == "pixels":
            # started from this trial's 3D ML joint solution when the study has it (the same
            # start register_pixels would compute itself)
            ml = solutions.get(("ml", "joint"))
            sol = register_pixels(
                s.pixels_src,
                s.pixels_dst,
                pixel_variance,
                camera=camera,
                mask=s.mask,
                initial=None if ml is None else (ml.rotation, ml.translation),
                throw=False,
            )
        else:
            sol = register(
                s.src,
                s.dst,
                s.src_cov,
                s.dst_cov,
                objective=objective,
                solver=solver,
                mask=s.mask,
                throw=False,
            )
        solutions[objective, solver] = sol
        err = jnp.concatenate(
            [sol.translation - s.translation, so3_log(sol.rotation @ s.rotation.T)]
        )
        nees = err @ psd_solve(sol.covariance, err)
        metrics.append(
            (
                jnp.linalg.norm(err[:3]),
                jnp.rad2deg(jnp.linalg.norm(err[3:])),
                sol.residual,
                err**2,
                nees,
                result_index(sol.result),
            )
        )
    crlb = registration_crlb(s.points_src, s.true_src_cov, s.true_dst_cov, s.rotation, s.mask)
    stacked = [jnp.stack(m) for m in zip(*metrics)]
    return TrialMetrics(*stacked, crlb_diagonal=jnp.diag(crlb), num_valid=jnp.sum(s.mask))


class RegistrationStudy(eqx.Module):
    r"""Aggregated study: axes `(pixel_variance, point_count, method)`.

    Attributes:
        methods: method labels.
        point_counts, pixel_variances: the grid.
        mean_translation_error, mean_rotation_error, mean_residual: paper B's Figs. 2, 3, 1.
        rmse_translation, rmse_rotation_deg: root mean squared errors.
        crlb_translation, crlb_rotation_deg: $\sqrt{\mathrm{mean\ tr\ CRLB}}$ per block
            (method-independent; shape `(num_var, num_counts)`).
        mse_over_crlb_translation, mse_over_crlb_rotation: efficiency ratios (1 = efficient).
        mean_nees: mean 6-dof NEES of the returned covariances (consistent ≈ 6).
        failure_rate: fraction of trials whose result was not `successful`.
        compile_seconds, run_seconds: wall times (compile of the one kernel, then all runs).
    """

    methods: tuple[str, ...] = eqx.field(static=True)
    point_counts: np.ndarray
    pixel_variances: np.ndarray
    num_trials: int = eqx.field(static=True)
    mean_translation_error: np.ndarray
    mean_rotation_error: np.ndarray
    mean_residual: np.ndarray
    rmse_translation: np.ndarray
    rmse_rotation_deg: np.ndarray
    crlb_translation: np.ndarray
    crlb_rotation_deg: np.ndarray
    mse_over_crlb_translation: np.ndarray
    mse_over_crlb_rotation: np.ndarray
    mean_nees: np.ndarray
    failure_rate: np.ndarray
    compile_seconds: float = eqx.field(static=True)
    run_seconds: float = eqx.field(static=True)


def map_trials(trial, keys: Shaped[PRNGKeyArray, " num_trials"], *args, batch_size: int,
               mesh: Mesh | None = None):  # fmt: skip
    """`trial(key, *args)` for every key, stacked along a leading trial axis.

    `lax.map` over chunks of `batch_size` vmapped trials (a remainder runs as one more vmap);
    `batch_size=1` is a plain `lax.map`, one trial at a time, with no `vmap` at all. With a
    `mesh` the trials are split over its devices (`map_trials_sharded`).
    """
    return map_trials_sharded(trial, keys, *args, mesh=mesh,
                              batch_size=None if batch_size == 1 else batch_size)  # fmt: skip


def registration_study(
    key: PRNGKeyArray,
    *,
    num_trials: int = 500,
    point_counts: Sequence[int] = (10, 20, 30, 50, 75, 100, 150, 200, 250, 300),
    pixel_variances: Sequence[float] = (0.1, 0.5),
    camera: StereoCamera | None = None,
    depth_range: tuple[float, float] = (600.0, 6000.0),
    methods: Sequence[tuple[str, str, str]] = REGISTRATION_METHODS,
    batch_size: int = 1,
    workers: int | None = None,
    mesh: Mesh | None = None,
    progress: bool = True,
) -> RegistrationStudy:
    """Run paper B's Monte Carlo study: `num_trials` trials per (σ², n) cell.

    One kernel is compiled (point count and pixel variance are traced, the point set is padded
    to `max(point_counts)`), then each grid cell is one call: by default (`batch_size=1`) a
    `lax.map` over the trials, one at a time, each trial's solvers running their own number
    of steps; `batch_size > 1` maps over chunks of that many vmapped trials (a vmapped
    iterative solve runs every lane until the slowest converges). The registration kernels
    work over `(n,)` arrays of point components, so a trial alone keeps the CPU's vector
    units busy: on a CPU the plain map compiles faster than chunks of vmapped trials and
    runs as fast, with the same tables. The cells run on
    `workers` host threads at once (default: one per CPU core, at most 4): XLA's CPU runtime
    keeps a single call's small kernels on about one core, and the cells are independent, so
    threads keep more cores busy (results identical: each cell is the same compiled call).
    With `batch_size > 1` under jaxlib 0.10 or later the cells run one at a time, and
    `workers > 1` is refused: two vmapped solves at once deadlock that jaxlib's CPU thread
    pool (`experiments._concurrency`). All trials use `throw=False`; failures are counted in
    `failure_rate`.

    With a `mesh` (`trial_mesh`: the devices of this host, or of every host after
    `initialize_distributed`) each cell's trials are split over its devices and the cells run
    one after another; the tables are those of the unsharded study to rounding (each trial is
    the same computation; see `map_trials_sharded`). Every process of a multi-host run
    returns the whole study.
    """
    camera = bumblebee() if camera is None else camera
    rotation, translation = paper_b_motion()
    max_points = int(max(point_counts))
    trial = functools.partial(
        registration_trial,
        camera=camera,
        rotation=rotation,
        translation=translation,
        max_points=max_points,
        depth_range=depth_range,
        methods=tuple(methods),
    )
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    # checked here, not after the ~30 s compile; vmapped trials hold batched LAPACK calls
    workers = check_workers(workers, batched_lapack=batch_size > 1 and mesh is None)
    batched = jax.jit(functools.partial(map_trials, trial, batch_size=min(batch_size, num_trials),
                                        mesh=mesh))  # fmt: skip
    keys = jr.split(key, (len(pixel_variances), len(point_counts), num_trials))

    def inputs(i, j):
        return replicated((keys[i, j], jnp.asarray(point_counts[j]),
                           jnp.asarray(pixel_variances[i], float)), mesh)  # fmt: skip

    t0 = time.perf_counter()
    compiled = batched.lower(*inputs(0, 0)).compile()
    compile_seconds = time.perf_counter() - t0
    cells = [(i, j) for i in range(len(pixel_variances)) for j in range(len(point_counts))]

    def run_cell(cell: tuple[int, int]) -> TrialMetrics:
        return gather(compiled(*inputs(*cell)))

    if mesh is not None:  # the devices share the cells' trials: one cell at a time
        workers = 1

    t0 = time.perf_counter()
    out = dict(
        zip(cells, run_concurrently(run_cell, cells, workers=workers, progress=progress,
                                    desc="registration study", unit="cell"))
    )  # fmt: skip
    run_seconds = time.perf_counter() - t0
    return _aggregate(
        out, methods, point_counts, pixel_variances, num_trials, compile_seconds, run_seconds
    )


def _aggregate(
    out, methods, point_counts, pixel_variances, num_trials, compile_seconds, run_seconds
):
    nv, nc, nm = len(pixel_variances), len(point_counts), len(methods)
    shape = (nv, nc, nm)
    fields = {
        k: np.zeros(shape)
        for k in [
            "mean_translation_error",
            "mean_rotation_error",
            "mean_residual",
            "rmse_translation",
            "rmse_rotation_deg",
            "mse_over_crlb_translation",
            "mse_over_crlb_rotation",
            "mean_nees",
            "failure_rate",
        ]
    }
    crlb_t, crlb_r = np.zeros((nv, nc)), np.zeros((nv, nc))
    ok_code = result_index(RESULTS.successful)
    for (i, j), m in out.items():
        ok = m.result == ok_code  # (trials, methods)
        w = ok.astype(float)
        denom = np.maximum(w.sum(0), 1)
        mean = lambda x: (x * w).sum(0) / denom
        fields["mean_translation_error"][i, j] = mean(m.translation_error)
        fields["mean_rotation_error"][i, j] = mean(m.rotation_error)
        fields["mean_residual"][i, j] = mean(m.residual)
        mse_t = mean(m.squared_error[..., :3].sum(-1))
        mse_r = mean(m.squared_error[..., 3:].sum(-1))
        fields["rmse_translation"][i, j] = np.sqrt(mse_t)
        fields["rmse_rotation_deg"][i, j] = np.rad2deg(np.sqrt(mse_r))
        bound_t = m.crlb_diagonal[:, :3].sum(-1).mean()
        bound_r = m.crlb_diagonal[:, 3:].sum(-1).mean()
        crlb_t[i, j], crlb_r[i, j] = np.sqrt(bound_t), np.rad2deg(np.sqrt(bound_r))
        fields["mse_over_crlb_translation"][i, j] = mse_t / bound_t
        fields["mse_over_crlb_rotation"][i, j] = mse_r / bound_r
        fields["mean_nees"][i, j] = mean(m.nees)
        fields["failure_rate"][i, j] = 1.0 - ok.mean(0)
    return RegistrationStudy(
        methods=tuple(label for label, _, _ in methods),
        point_counts=np.asarray(point_counts),
        pixel_variances=np.asarray(pixel_variances),
        num_trials=num_trials,
        crlb_translation=crlb_t,
        crlb_rotation_deg=crlb_r,
        compile_seconds=compile_seconds,
        run_seconds=run_seconds,
        **fields,
    )


def study_table_rows(study: RegistrationStudy) -> list[dict]:
    """Flat rows (one per σ², n, method) for CSV/Markdown output."""
    rows = []
    for i, var in enumerate(study.pixel_variances):
        for j, n in enumerate(study.point_counts):
            for k, name in enumerate(study.methods):
                rows.append(
                    {
                        "pixel_variance": float(var),
                        "num_points": int(n),
                        "method": name,
                        "mean_residual_mm": study.mean_residual[i, j, k],
                        "mean_translation_error_mm": study.mean_translation_error[i, j, k],
                        "mean_rotation_error_deg": study.mean_rotation_error[i, j, k],
                        "rmse_translation_mm": study.rmse_translation[i, j, k],
                        "crlb_translation_mm": study.crlb_translation[i, j],
                        "mse_over_crlb_translation": study.mse_over_crlb_translation[i, j, k],
                        "mse_over_crlb_rotation": study.mse_over_crlb_rotation[i, j, k],
                        "mean_nees_6dof": study.mean_nees[i, j, k],
                        "failure_rate": study.failure_rate[i, j, k],
                    }
                )
    return rows
