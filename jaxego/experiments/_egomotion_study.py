r"""Paper A's experiments (§IV): the corridor run with an injected odometry error
(its Fig. 11) and the complex-environment error table (its Table I), in simulation.

Runs are vmapped in chunks; each finished chunk is saved to `out_dir/partial/` so an
interrupted study resumes without losing trials.
"""

import functools
import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from jax.sharding import Mesh
from jaxtyping import PRNGKeyArray

from .._angles import wrap_angle
from .._custom_types import PRNGKeys
from .._sharding import agree, agree_text, gather, is_writer, map_trials_sharded
from ..filtering import (
    AbstractEgoMotionMethod,
    FilterSettings,
    WindowFilter,
    WithoutKalman,
    WithoutUncertainty,
    plan_egomotion_lattice,
    run_egomotion,
)
from ..geometry import se2_between
from ..scan_matching import LatticeShape, MatchParameters
from ..sensors import paper_a_omnistereo
from ..sim import (
    DifferentialDrive,
    cluttered_room,
    cord_bump,
    corridor,
    dead_reckoning,
    room_loop,
    simulate_run,
    straight_controls,
)
from ._scan_match_study import CHI2_3_95, CHI2_3_MEDIAN, nees_band, recommended_parameters

#: paper A Table I: error std of x (mm), y (mm), θ (rad) in robot-local coordinates
PAPER_A_TABLE_I = {
    "proposed": (147.03, 107.07, 0.17),
    "without_kalman": (173.44, 139.88, 0.3),
    "without_uncertainty": (274.42, 156.5, 0.18),
}
#: the odometry model of the studies: per 150 mm step σ ≈ 9 mm per wheel (0.03 rad of heading)
#: and 24 mm of lateral slip
STUDY_ROBOT = dict(wheel_slip=0.7, lateral_slip=2.0)
#: the window filter's match correlation ρ for the room study's settings (k = 5, 360
#: bearings, `STUDY_LATTICE`, `method_parameters("proposed")`), from
#: `calibrate_match_correlation(jr.split(jr.PRNGKey(100), 40), iterations=9)`
STUDY_MATCH_CORRELATION = 0.284
#: lattice of the studies: `plan_egomotion_lattice` of a 150 mm step's odometry covariance
#: (inflated ×2, 3σ): 5 × 3 × 17 at 1° bins
STUDY_LATTICE = LatticeShape(5, 3, 17, n_sigma=3.0)


def method_parameters(method: str, kappa: float = 0.45) -> MatchParameters:
    """Matcher settings per method: the calibrated-κ likelihood matcher for the methods that
    use a covariance (κ from the scan-match study), the paper's κ = 1 rule for [7] (which
    only takes the minimum). The lattice is 3σ (`STUDY_LATTICE`)."""
    if method == "without_uncertainty":
        return MatchParameters.paper()
    return recommended_parameters(kappa)


def _agree_json(path: Path):
    """The JSON in `path` as process 0 reads it, on every process."""
    return json.loads(agree_text(path.read_text() if is_writer() else ""))


def _agree_npz(path: Path) -> dict:
    """A saved chunk (`np.savez`) as process 0 reads it, on every process (the others need
    not see the file)."""
    if jax.process_count() == 1:
        return dict(np.load(path))
    data = dict(np.load(path)) if is_writer() else {}
    meta = {n: [list(a.shape), str(a.dtype)] for n, a in data.items()}
    meta = json.loads(agree_text(json.dumps(meta)))
    return {n: np.asarray(agree(data.get(n, np.zeros(tuple(shape), np.dtype(dtype)))))
            for n, (shape, dtype) in meta.items()}  # fmt: skip


def study_method(name: str, k: int = 5, match_correlation=0.0) -> AbstractEgoMotionMethod:
    """The studies' estimator of each of paper A's methods: `WindowFilter` with window `k`
    and match correlation ρ for `"proposed"` (the paper's filter: no re-matches),
    `WithoutKalman(k)` for `"without_kalman"`, `WithoutUncertainty()` for
    `"without_uncertainty"`."""
    if name == "proposed":
        return WindowFilter(k=k, settings=FilterSettings(match_correlation=match_correlation),
                            max_rematches=0)  # fmt: skip
    if name == "without_kalman":
        return WithoutKalman(k=k)
    if name == "without_uncertainty":
        return WithoutUncertainty()
    raise ValueError(f"method must be 'proposed', 'without_kalman' or 'without_uncertainty', "
                     f"got {name!r}")  # fmt: skip


def corridor_experiment(
    key: PRNGKeyArray, *, num_steps: int = 14, step: float = 115.0, k: int = 5,
    bump_step: int = 5, bump=(0.0, 90.0, 0.05), num_bearings: int = 360, n_sigma: float = 4.5,
) -> dict:  # fmt: skip
    """Paper A §IV-A: straight drive in the corridor, an odometry error injected at
    `bump_step` ("the robot went over a cord"). Returns trajectories (T, 3) in the first
    scan's frame for truth, dead reckoning, the proposed method and [7], plus their errors."""
    controls = straight_controls(num_steps, step)
    inj = cord_bump(num_steps, bump_step, bump)
    run = simulate_run(
        key, corridor(), jnp.asarray([0.0, -800.0, math.pi / 2]), controls,
        paper_a_omnistereo(), DifferentialDrive(**STUDY_ROBOT), injected_errors=inj,
        num_bearings=num_bearings,
    )  # fmt: skip
    out = {"truth": np.asarray(run.true_relative)}
    out["dead reckoning"] = np.asarray(dead_reckoning(jnp.zeros(3), run.odometry[1:]))
    for method in ("proposed", "without_uncertainty"):
        # a lattice wide enough (n_sigma) to contain the truth despite the injected error,
        # which lies outside the odometry model
        params = method_parameters(method)
        shape = plan_egomotion_lattice(
            run.odometry_cov, bearing_step=2 * math.pi / num_bearings, n_sigma=n_sigma,
            spacing=50.0,
        )
        sol = run_egomotion(
            run.profiles, run.odometry, run.odometry_cov, sensor=paper_a_omnistereo(),
            method=study_method(method, k), params=params, lattice_shape=shape,
        )  # fmt: skip
        out[method] = np.asarray(sol.poses)
        out[method + " cov"] = np.asarray(sol.covariances)
    return out


def _room_run(key: PRNGKeyArray, world, num_steps: int, num_bearings: int):
    """A run starting at a random place of the room's (obstacle-free) loop path, heading
    along it, driving 150 mm steps with gentle random turns (σ 0.03 rad per step)."""
    loop = jnp.asarray(room_loop(num=200))
    k_start, k_turn, k_run = jr.split(key, 3)
    start = loop[jr.randint(k_start, (), 0, loop.shape[0])]
    turns = 0.03 * jr.normal(k_turn, (num_steps,), loop.dtype)
    controls = jnp.stack([jnp.full((num_steps,), 150.0, loop.dtype), turns], -1)
    return simulate_run(
        k_run, world, start, controls, paper_a_omnistereo(), DifferentialDrive(**STUDY_ROBOT),
        num_bearings=num_bearings,
    )  # fmt: skip


@functools.partial(jax.jit, static_argnames=("method", "k", "num_steps", "num_bearings",
                                             "lattice_shape", "mesh"))  # fmt: skip
def room_trials(
    keys, world, *, method: str, k: int = 5, num_steps: int = 12, num_bearings: int = 360,
    params: MatchParameters | None = None, match_correlation=0.0,
    lattice_shape: LatticeShape = STUDY_LATTICE, mesh: Mesh | None = None,
) -> dict:  # fmt: skip
    """Per-step ego-motion errors in robot-local coordinates over room runs.

    The runs are mapped one at a time (`lax.map`), not vmapped: each run is a `lax.scan` of
    vectorised window-filter steps already; on a CPU the map traces, compiles and runs
    faster than `vmap`, with the same NEES.

    `match_correlation` (traced) is the filter's ρ (proposed method only). With a `mesh`
    (`trial_mesh`) the runs are split over its devices.
    Returns a dict of arrays `(N, T-1, ...)`: `error` (estimated − true ego-motion, θ
    wrapped), `nees` (3 dof, of the estimated ego-motion covariance), `pose_nees` (of the
    global pose and its covariance) and `used`.
    """

    def one(key, world, params, match_correlation):
        run = _room_run(key, world, num_steps, num_bearings)
        sol = run_egomotion(
            run.profiles, run.odometry, run.odometry_cov, sensor=paper_a_omnistereo(),
            method=study_method(method, k, match_correlation), params=params,
            lattice_shape=lattice_shape,
        )  # fmt: skip
        true_ego = se2_between(run.true_poses[:-1], run.true_poses[1:])
        e = sol.ego_motions[1:] - true_ego
        e = e.at[:, 2].set(wrap_angle(e[:, 2]))
        nees = jnp.einsum("ti,tij,tj->t", e, jnp.linalg.inv(sol.ego_covariances[1:]), e)
        g = sol.poses[1:] - run.true_relative[1:]
        g = g.at[:, 2].set(wrap_angle(g[:, 2]))
        pose_nees = jnp.einsum("ti,tij,tj->t", g, jnp.linalg.inv(sol.covariances[1:]), g)
        return {"error": e, "nees": nees, "pose_nees": pose_nees,
                "used": jnp.sum(sol.match_used[1:], -1)}  # fmt: skip

    return map_trials_sharded(one, keys, world, params, match_correlation, mesh=mesh)


def study_room():
    """The cluttered room of the studies (fixed obstacles, a clear loop path)."""
    return cluttered_room(jr.PRNGKey(7), clear_path=jnp.asarray(
        np.concatenate([room_loop()[:, :2], room_loop()[:1, :2]])))  # fmt: skip


def calibrate_match_correlation(
    keys: PRNGKeys, world=None, *, k: int = 5, num_steps: int = 12,
    num_bearings: int = 360, params: MatchParameters | None = None, iterations: int = 8,
    lattice_shape: LatticeShape = STUDY_LATTICE, mesh: Mesh | None = None,
) -> tuple[float, list[dict]]:  # fmt: skip
    r"""Choose the window filter's match correlation ρ on simulated calibration runs.

    The filter fuses the $k + 1$ matches of a scan as independent (the paper's model), but
    they share the current scan, its odometry-based priors and overlapping previous scans, so
    the fused covariance is too small; `window_step` inflates each of the m matches of a step
    by $1 + (m - 1)\rho$ (equicorrelated matches). The rule, the same as for κ
    (`calibrate_kappa`): the *median* per-step ego-motion NEES over the calibration runs
    equals the χ²(3) median — the median, because the mean is dominated by the rare steps
    whose truth falls off the lattice (one such step can double it). The median NEES falls
    as ρ grows, so ρ ∈ [0, 0.99] is found by bisection (`iterations` runs of the calibration
    set, one compiled kernel: ρ is traced). Use keys independent of the evaluation's.

    Returns:
        `(rho, history)`: the bisection's final ρ, and per run the ρ and the mean and median
        NEES it gave (ρ = 0, the independent-match filter, is the first).
    """
    world = study_room() if world is None else world
    params = method_parameters("proposed") if params is None else params
    if iterations < 1:
        raise ValueError(f"iterations must be ≥ 1, got {iterations}")

    def median_nees(rho):
        res = room_trials(keys, world, method="proposed", k=k, num_steps=num_steps,
                          num_bearings=num_bearings, params=params,
                          match_correlation=jnp.asarray(rho),
                          lattice_shape=lattice_shape, mesh=mesh)  # fmt: skip
        nees = np.asarray(res["nees"]).reshape(-1)
        history.append({"rho": rho, "mean_nees": float(nees.mean()),
                        "median_nees": float(np.median(nees))})  # fmt: skip
        return history[-1]["median_nees"]

    history: list[dict] = []
    lo, hi = 0.0, 0.99
    if median_nees(lo) <= CHI2_3_MEDIAN:
        return lo, history
    for _ in range(iterations - 1):
        mid = 0.5 * (lo + hi)
        if median_nees(mid) > CHI2_3_MEDIAN:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi), history


def table_one(
    key: PRNGKeyArray, *, num_trials: int = 40, chunk: int = 10, k: int = 5, num_steps: int = 12,
    match_correlation: float | None = None, calibration_trials: int = 40,
    out_dir: str | Path | None = None, progress: bool = True, mesh: Mesh | None = None,
) -> list[dict]:  # fmt: skip
    """Paper A Table I in simulation: error std of the per-step ego-motion (robot-local x, y,
    θ) for the proposed method, [8] and [7], with coverage and mean NEES of the per-step
    ego-motion and of the global pose.

    The proposed method appears twice: with the paper's independent-match model (ρ = 0) and
    with the filter's match correlation ρ chosen by `calibrate_match_correlation` on
    `calibration_trials` runs whose keys are independent of the table's (or the given
    `match_correlation`). Trials run in chunks of `chunk` vmapped runs; with `out_dir`,
    each finished chunk is saved (`partial/<method>_<i>….npz`) and reused on a restart.
    With a `mesh` (`trial_mesh`) each chunk's runs are split over its devices; in a
    multi-host run process 0 writes the saved chunks and says which exist.
    """
    from tqdm.auto import tqdm

    world = study_room()
    keys = jr.split(key, num_trials)
    part = Path(out_dir) / "partial" if out_dir is not None else None
    if part is not None and is_writer():
        part.mkdir(parents=True, exist_ok=True)
    calibration = []
    if match_correlation is None:
        cal_file = part / f"rho_{calibration_trials}_{num_steps}_{k}.json" if part else None
        saved = cal_file is not None and agree(cal_file.exists())
        if saved:
            rho, calibration = _agree_json(cal_file)
        else:
            rho, calibration = calibrate_match_correlation(
                jr.split(jr.fold_in(key, 1), calibration_trials), world, k=k,
                num_steps=num_steps, mesh=mesh,
            )  # fmt: skip
            if cal_file is not None and is_writer():
                cal_file.write_text(json.dumps([rho, calibration]))
    else:
        rho = float(match_correlation)
    variants = (("proposed", "proposed", 0.0), ("proposed_calibrated", "proposed", rho),
                ("without_kalman", "without_kalman", 0.0),
                ("without_uncertainty", "without_uncertainty", 0.0))  # fmt: skip
    n_chunks = math.ceil(num_trials / chunk)
    bar = tqdm(total=len(variants) * n_chunks, disable=not progress, desc="Table I")
    rows = []
    for name, method, corr in variants:
        parts = []
        for c in range(n_chunks):
            stem = f"{name}_{c:04d}_{chunk}_{num_steps}_{k}_{corr:.6g}"
            f = part / f"{stem}.npz" if part else None
            if f is not None and agree(f.exists()):
                parts.append(_agree_npz(f))
            else:
                res = room_trials(keys[c * chunk:(c + 1) * chunk], world, method=method, k=k,
                                  num_steps=num_steps, params=method_parameters(method),
                                  match_correlation=jnp.asarray(corr), mesh=mesh)  # fmt: skip
                res = gather(res)
                if f is not None and is_writer():
                    np.savez(f, **res)
                parts.append(res)
            bar.update()
        err = np.concatenate([p["error"] for p in parts]).reshape(-1, 3)
        nees = np.concatenate([p["nees"] for p in parts]).reshape(-1)
        pose_nees = np.concatenate([p["pose_nees"] for p in parts])
        rows.append({
            "method": name,
            "match_correlation": corr,
            "std": err.std(axis=0).tolist(),
            "rmse": np.sqrt(np.mean(err**2, axis=0)).tolist(),
            "coverage_95": float(np.mean(nees <= CHI2_3_95)),
            "mean_nees": float(np.mean(nees)),
            "median_nees": float(np.median(nees)),
            "final_pose_mean_nees": float(np.mean(pose_nees[:, -1])),
            "num_steps": int(nees.size),
            "num_runs": int(pose_nees.shape[0]),
            "paper": PAPER_A_TABLE_I[method],
            "calibration": calibration if name == "proposed_calibrated" else [],
        })  # fmt: skip
    bar.close()
    return rows


def table_one_markdown(rows: list[dict]) -> str:
    """Table I next to the paper's numbers, with the NEES bands of the per-step ego-motions
    and of the final global poses."""
    n, runs = rows[0]["num_steps"], rows[0]["num_runs"]
    lo, hi = nees_band(n)
    plo, phi = nees_band(runs)
    out = [
        f"Per-step ego-motion error, robot-local, {n} steps of {runs} runs per method "
        f"(mean NEES 95 % band [{lo:.2f}, {hi:.2f}]; final global pose: [{plo:.2f}, "
        f"{phi:.2f}]).",
        "",
        "| method | std x (mm) | std y (mm) | std θ (rad) | paper x / y / θ | 95 % coverage "
        "| mean NEES | median NEES | final pose NEES |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    label = {"proposed": "proposed, independent matches (ρ = 0)",
             "without_kalman": "without Kalman filter [8]",
             "without_uncertainty": "without uncertainty [7]"}  # fmt: skip
    for r in rows:
        if r["method"] == "proposed_calibrated":
            label[r["method"]] = f"proposed, calibrated ρ = {r['match_correlation']:.3f}"
    for r in rows:
        s, p = r["std"], r["paper"]
        out.append(
            f"| {label[r['method']]} | {s[0]:.2f} | {s[1]:.2f} | {s[2]:.4f} | "
            f"{p[0]} / {p[1]} / {p[2]} | {100 * r['coverage_95']:.0f} % | "
            f"{r['mean_nees']:.2f} | {r['median_nees']:.2f} | {r['final_pose_mean_nees']:.2f} |"
        )
    order = [r["method"] for r in sorted(rows, key=lambda r: np.hypot(*r["std"][:2]))]
    out.append("")
    out.append(
        "Ordering by position error (best first): " + " < ".join(label[m] for m in order)
        + " (paper: proposed < [8] < [7])."
    )
    return "\n".join(out) + "\n"
