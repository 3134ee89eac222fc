"""The small sharded computations of `test_sharding.py`, run alike on one device (in the
test) and on meshes (in `_sharded_run.py`'s subprocesses)."""

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np

import jaxego
from jaxego import sim
from jaxego.calibration import matcher_nll
from jaxego.experiments import match_trials, recommended_parameters, registration_study

#: the closed-form method only: a study that compiles in seconds
CLOSED_FORM = (("euclidean", "euclidean", "closed_form"),)
STUDY_FIELDS = ("mean_translation_error", "mean_rotation_error", "mean_residual",
                "rmse_translation", "mean_nees", "failure_rate")  # fmt: skip
SHAPE = jaxego.LatticeShape(3, 3, 3)


def small_study(mesh) -> dict:
    """7 trials (not a multiple of 2 or 4: the last device's share is padded) per cell."""
    study = registration_study(jr.PRNGKey(3), num_trials=7, point_counts=(8, 12),
                               pixel_variances=(0.5,), methods=CLOSED_FORM, workers=1,
                               mesh=mesh, progress=False)  # fmt: skip
    return {f: np.asarray(getattr(study, f)).tolist() for f in STUDY_FIELDS}


def loss_and_gradient(mesh) -> tuple[float, list[float]]:
    """`matcher_nll` over 5 simulated pairs and its gradient in (κ, χ² level)."""
    sensor = jaxego.OmniStereoSensor(150.0, 300.0, 1.0)
    scene = sim.cluttered_room_scene(jr.PRNGKey(7), num_bearings=36, sensor=sensor)
    p = jax.vmap(lambda k: sim.simulate_scan_pair(k, scene))(jr.split(jr.PRNGKey(1), 5))
    data = (p.current, p.previous, p.prior_mean, p.prior_cov, p.truth)

    def loss(theta):
        params = jaxego.MatchParameters(kappa=theta[0], chi2_level=theta[1],
                                        kappa_rule="likelihood", cell_variance=True,
                                        covariance="response", refinement_passes=0,
                                        max_edge_mass=1.0, min_inlier_fraction=0.0)  # fmt: skip
        return matcher_nll(*data, sensor=sensor, lattice_shape=SHAPE, params=params,
                           mesh=mesh)[0]  # fmt: skip

    value, grad = jax.jit(jax.value_and_grad(loss))(jnp.asarray([2.0, 0.95]))
    return float(value), np.asarray(grad).tolist()


def scan_trials(mesh) -> dict:
    """The scan-match study's trials (`match_trials`: lattices, then the response) on 5
    simulated pairs of a small room."""
    sensor = jaxego.OmniStereoSensor(150.0, 300.0, 1.0)
    scene = sim.cluttered_room_scene(jr.PRNGKey(7), num_bearings=36, sensor=sensor)
    t = match_trials(jr.split(jr.PRNGKey(2), 5), scene, SHAPE, recommended_parameters(0.5), mesh)
    return {"error": np.asarray(t.error).tolist(), "nees": np.asarray(t.nees).tolist()}


#: Table I's size in the resume checks: 2 runs of 3 steps, one run a chunk
TABLE_ONE = dict(num_trials=2, chunk=1, num_steps=3, calibration_trials=4)


def small_table_one(out_dir, mesh) -> list[dict]:
    """`table_one` at `TABLE_ONE`'s size, resumed from `out_dir/partial/` where chunks were
    saved (ρ read from its saved calibration, which must be there)."""
    from jaxego.experiments import table_one

    return table_one(jr.PRNGKey(11), out_dir=out_dir, progress=False, mesh=mesh, **TABLE_ONE)
