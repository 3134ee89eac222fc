"""The study commands' device and host options: `--devices N` (default: every local device)
and `--coordinator HOST:PORT --num-processes P --process-id I` for a run over several hosts
(`jax.distributed`). Process 0 writes the output folder; every process runs its share of the
trials."""

import argparse

from ._errors import CommandError


def add_device_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--devices", type=int, default=None, metavar="N",
                   help="devices of this process to split the trials over (default: all)")  # fmt: skip
    p.add_argument("--coordinator", type=str, default=None, metavar="HOST:PORT",
                   help="join a multi-host run through this coordinator (process 0's address)")  # fmt: skip
    p.add_argument("--num-processes", type=int, default=None, metavar="P",
                   help="processes in the multi-host run")  # fmt: skip
    p.add_argument("--process-id", type=int, default=None, metavar="I",
                   help="this process's index, 0..P-1 (process 0 writes the files)")  # fmt: skip


def study_mesh_from(args):
    """Check the options, join the multi-host run if asked (before any other JAX work), and
    return the study's mesh (`None`: one device, the unsharded study)."""
    multi = (args.coordinator, args.num_processes, args.process_id)
    if any(v is not None for v in multi) and not all(v is not None for v in multi):
        raise CommandError("--coordinator, --num-processes and --process-id go together")
    if args.devices is not None and args.devices < 1:
        raise CommandError(f"--devices must be at least 1, got {args.devices}")
    from ..experiments import initialize_distributed, study_mesh

    if args.coordinator is not None:
        try:
            initialize_distributed(args.coordinator, args.num_processes, args.process_id)
        except ValueError as err:
            raise CommandError(str(err)) from None
    try:
        return study_mesh(args.devices)
    except ValueError as err:
        raise CommandError(f"--devices: {err}") from None
