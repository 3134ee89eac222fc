"""Run by `test_sharding.py` in a subprocess: paper A's Table I (`table_one`), small, resumed
from the chunks saved in `OUT_DIR/partial/`, on a mesh of every device there is:

    python -m tests._sharded_resume DEVICES OUT_DIR [COORDINATOR NUM_PROCESSES PROCESS_ID]

Prints one JSON line: the table's rows and which process writes. In a multi-host run only
process 0 need see `OUT_DIR` (each process may be given its own folder)."""

import json
import os
import sys

devices = int(sys.argv[1])
os.environ["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"

import jax  # noqa: E402

if len(sys.argv) > 3:
    from jaxego.experiments import initialize_distributed

    initialize_distributed(sys.argv[3], int(sys.argv[4]), int(sys.argv[5]))
jax.config.update("jax_enable_x64", True)

from jaxego.experiments import is_writer, study_mesh  # noqa: E402
from tests._sharded_cases import small_table_one  # noqa: E402

rows = small_table_one(sys.argv[2], study_mesh())
print(json.dumps({"writer": is_writer(), "processes": jax.process_count(), "rows": rows}))
