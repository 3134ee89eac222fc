"""The `jaxego` command line: paper reproductions and runs on real logs and image folders.

Each sub-command lives in its own module with `add_arguments(parser)` and `run(args)`;
`REPRODUCTIONS` lists those that `jaxego reproduce` runs, in order, with the arguments of a
quick reproduction run; `REPRODUCTION_COMMANDS` maps a reproduction that is a sub-command
with fixed arguments (e.g. `laser-window`: `laser-odometry --method proposed`) to them.
New sub-commands register themselves in `COMMANDS`. `jaxego reproduce`
writes `INDEX.md` into its output folder: each reproduction's command, wall time and files.
"""

import argparse
import datetime
import os
import platform
import shlex
import sys
import time
from pathlib import Path

from . import (
    _egomotion,
    _laser_odometry,
    _registration,
    _scan_match,
    _stereo_lab,
    _stereo_odometry,
)
from ._errors import CommandError

#: name -> (module with add_arguments/run, help text)
COMMANDS = {
    "registration-study": (_registration, "paper B's Monte Carlo registration study (Figs. 1–3)"),
    "scan-match-study": (_scan_match, "paper A's scan matcher: accuracy and NEES in two worlds"),
    "egomotion-study": (_egomotion, "paper A's corridor experiment (Fig. 11) and Table I"),
    "laser-odometry": (_laser_odometry, "laser odometry on a CARMEN log (default: the Intel lab log)"),
    "stereo-odometry": (_stereo_odometry, "paper B on a stereo image folder (EuRoC or rectified)"),
    "stereo-lab-study": (_stereo_lab, "paper B's lab test (Table 2) on rendered stereo sequences"),
}
#: sub-commands that `jaxego reproduce` runs, with extra CLI arguments for a quick run
REPRODUCTIONS = {
    "registration-study": ["--trials", "60", "--points", "10,20,50,100,200,300"],
    "scan-match-study": ["--trials", "40", "--calibration", "40"],
    "egomotion-study": ["--trials", "6", "--chunk", "6", "--steps", "8",
                        "--calibration-trials", "6"],
    "laser-odometry": ["--scans", "600"],
    "laser-window": ["--scans", "600"],
    "stereo-lab-study": ["--steps", "10", "--frames", "8"],
}
#: reproductions that run a sub-command with arguments: name -> (sub-command, arguments)
REPRODUCTION_COMMANDS = {
    "laser-window": ("laser-odometry", ["--method", "proposed"]),  # paper A's window filter
}


def compile_cache_dir(environ=os.environ, configured: str | None = None) -> str | None:
    """Where the CLI keeps JAX's persistent compilation cache, or `None` for no cache.

    A run compiles its kernels once: a second run of the same command (the same shapes and
    settings) reads them back instead of compiling them again (the registration study's kernel
    alone takes ~30 s). `configured`, a cache directory already set for JAX (e.g. through
    `JAX_COMPILATION_CACHE_DIR`, or by a test suite), wins; else `JAXEGO_CACHE_DIR`; else
    `~/.cache/jaxego/jax`. `JAXEGO_CACHE_DIR=off` turns it off. Only programs without host
    callbacks can be cached: JAX skips those that raise through `eqx.error_if`, which is why
    the CLI's batch kernels run with `throw=False`. The cache has no size limit (JAX's limit
    needs the `filelock` package); delete the directory to clear it.
    """
    if configured:
        return configured
    path = environ.get("JAXEGO_CACHE_DIR", "")
    if path.strip().lower() in ("off", "none", "0", "false"):
        return None
    return path or str(Path.home() / ".cache" / "jaxego" / "jax")


def _enable_compile_cache() -> None:
    import jax

    configured = jax.config.jax_compilation_cache_dir
    path = compile_cache_dir(configured=configured)
    if path is not None and path != configured:
        jax.config.update("jax_compilation_cache_dir", path)


def _version() -> str:
    from .. import __version__

    return __version__


def _files_under(folder: Path) -> list[str]:
    if not folder.is_dir():
        return []
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())


def write_reproduction_index(out: Path, runs: list[dict]) -> Path:
    """Write `out/INDEX.md`: one section per reproduction run (its command, wall time, files).

    Args:
        out: the `jaxego reproduce` output folder.
        runs: in order, `{"name", "argv", "seconds", "folder"}` per reproduction (and its
            `"command"` when that is not the name).

    Returns:
        The path of the index.
    """
    import jax

    lines = [
        "# jaxego reproduce",
        "",
        f"jaxego {_version()}, jax {jax.__version__}, {jax.default_backend()} backend, "
        f"Python {platform.python_version()}, "
        f"{datetime.datetime.now().astimezone().isoformat(timespec='seconds')}.",
        f"Total wall time {sum(r['seconds'] for r in runs):.0f} s.",
        "",
    ]
    for run in runs:
        folder = Path(run["folder"])
        files = _files_under(folder)
        shown = folder.relative_to(out) if folder.is_relative_to(out) else folder
        lines += [
            f"## {run['name']}",
            "",
            f"`jaxego {shlex.join([run.get('command', run['name']), *run['argv']])}` — "
            f"{run['seconds']:.1f} s wall, "
            f"{len(files)} files in `{shown}/`:",
            "",
        ]
        lines += [f"- `{f}`" for f in files] or ["- (no files)"]
        lines.append("")
    path = out / "INDEX.md"
    out.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines), encoding="utf-8")
    return path


def _fail(command: str, err: BaseException, debug: bool) -> int:
    if debug:
        raise err
    text = str(err).strip().splitlines()
    print(f"jaxego {command}: error: {text[0] if text else type(err).__name__}", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `jaxego` console script.

    A command's bad input (a missing or corrupt file, an option out of range) is one line on
    stderr and exit status 2 (`--debug`: the traceback); an interrupt is exit status 130.
    """
    parser = argparse.ArgumentParser(prog="jaxego", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"jaxego {_version()}")
    parser.add_argument("--debug", action="store_true",
                        help="show the traceback of an error instead of one line")  # fmt: skip
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (module, help_text) in COMMANDS.items():
        module.add_arguments(sub.add_parser(name, help=help_text))
    rep = sub.add_parser("reproduce", help="run every paper reproduction into one folder")
    rep.add_argument("--out", type=Path, default=Path("reproduce_out"))
    rep.add_argument("--quick", action="store_true", help="small sizes (smoke run, ~6 min)")
    rep.add_argument("--only", type=str, default=None, help="comma-separated subset")
    args = parser.parse_args(argv)
    _enable_compile_cache()
    if args.command == "reproduce":
        chosen = args.only.split(",") if args.only else list(REPRODUCTIONS)
        for name in chosen:
            if name not in REPRODUCTIONS:
                parser.error(f"unknown reproduction {name!r}; choose from {sorted(REPRODUCTIONS)}")
        runs = []
        for name in chosen:
            command, base_argv = REPRODUCTION_COMMANDS.get(name, (name, []))
            module, _ = COMMANDS[command]
            p = argparse.ArgumentParser(prog=f"jaxego {command}")
            module.add_arguments(p)
            folder = args.out / name.replace("-", "_")
            sub_argv = [*base_argv, *(REPRODUCTIONS[name] if args.quick else []),
                        "--out", str(folder)]  # fmt: skip
            sub_args = p.parse_args(sub_argv)
            print(f"== {name}")
            start = time.perf_counter()
            module.run(sub_args)
            runs.append(dict(name=name, command=command, argv=sub_argv,
                             seconds=time.perf_counter() - start, folder=folder))  # fmt: skip
            write_reproduction_index(args.out, runs)  # after each run: a partial run keeps one
        print(f"index: {args.out / 'INDEX.md'}")
        return 0
    module, _ = COMMANDS[args.command]
    from ..io import ParseError

    try:
        module.run(args)
    except (CommandError, ParseError, ValueError, OSError) as err:
        return _fail(args.command, err, args.debug)
    except KeyboardInterrupt:
        print(f"jaxego {args.command}: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
