"""Run by `test_sharding.py` in a subprocess (its devices and hosts are set before JAX starts):

    python -m tests._sharded_run DEVICES [COORDINATOR NUM_PROCESSES PROCESS_ID]

Prints one JSON line: the closed-form registration study's tables, the matcher-tuning loss
with its gradient and the scan-match study's trials, each computed on a mesh of every device
there is."""

import json
import os
import sys

devices = int(sys.argv[1])
os.environ["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"

import jax  # noqa: E402

if len(sys.argv) > 2:
    from jaxego.experiments import initialize_distributed

    initialize_distributed(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]))
jax.config.update("jax_enable_x64", True)

from jaxego.experiments import is_writer, study_mesh  # noqa: E402
from tests._sharded_cases import loss_and_gradient, scan_trials, small_study  # noqa: E402

mesh = study_mesh()
study = small_study(mesh)
loss, grad = loss_and_gradient(mesh)
scan = scan_trials(mesh)
print(json.dumps({"devices": 1 if mesh is None else int(mesh.devices.size),
                  "processes": jax.process_count(), "writer": is_writer(), "study": study,
                  "loss": loss, "gradient": grad, "scan": scan}))  # fmt: skip
