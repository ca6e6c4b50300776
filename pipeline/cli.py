"""The `flexid` command: one subcommand per pipeline stage, plus benchmarks and sweeps.

Every stage reads params.yaml (validated before any work), writes its outputs atomically and exits
non-zero with one clear message when its input or parameters are wrong.

The subcommands are built from their declarations (`pipeline.commands.STAGES`, `pipeline.bench.BENCH`,
`pipeline.sweep.SWEEP`): a name, what it does, its arguments with their defaults, whether it fans out over
workers, and the function it calls. This module only turns a declaration into an argparse parser and a parsed
command line into that call.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import importlib
import logging
import os
import sys
import threading
from collections.abc import Callable, Sequence
from pathlib import Path

from pipeline import __version__, config, fsutil
from pipeline.commands import STAGES, Arg, Command, Group, path
from pipeline.errors import FlexidError


def _function(target: str) -> Callable:
    """`"module:function"` imported (only when the command runs: `flexid --help` imports no stage)."""
    module, name = target.split(":")
    return getattr(importlib.import_module(module), name)


def _add_arg(parser: argparse.ArgumentParser, arg: Arg) -> None:
    flags = (arg.short, arg.flag) if arg.short else (arg.flag,)
    parser.add_argument(*flags, help=arg.help, **arg.options)


def _add_workers(parser: argparse.ArgumentParser, what: str) -> None:
    """--workers and --ray-address: where the stage's independent items (its `what`) run."""
    parser.add_argument(
        "--workers",
        type=int,
        default=None,
        help=f"how many of its {what} run at once, as Ray tasks (1: serially in this process, without Ray); "
        "default: $FLEXID_WORKERS, else every core of this machine (or of the cluster at --ray-address). "
        "The outputs are the same whatever the number",
    )
    parser.add_argument(
        "--ray-address",
        default=None,
        help="a running Ray cluster to send the work to: its head's HOST:6379 (default $RAY_ADDRESS); its "
        "workers must see the same data paths (README: 'Running on a cluster')",
    )


def _invoke(command: Command, args: argparse.Namespace) -> None:
    """Call the command's function with the parsed arguments, by keyword (pipeline.commands' convention)."""
    for arg in command.args:
        given = getattr(args, arg.dest)
        if arg.instead is not None and given not in (None, False):
            result = _function(arg.instead)() if given is True else _function(arg.instead)(given)
            print(result if isinstance(result, str) else "\n".join(result))
            return
    kwargs = {arg.target: getattr(args, arg.dest) for arg in command.args if arg.instead is None}
    folders, files, inputs, file_folders = _declared_paths(command, args)
    fsutil.check_stage_paths(
        folders, files, inputs, file_folders
    )  # before anything is read (params included)
    if command.params is not None:
        from pipeline.params import load_params

        kwargs["params"] = load_params(args.params)
    if command.metrics is not None:
        kwargs["metrics_path"] = args.metrics
    if command.outputs or command.inputs:  # the stage's own: fit's models/<name>, ingest's episodes_dir
        more = {k: v for k, v in kwargs.items() if k != "params"}
        folders.update(_function(command.outputs)(kwargs["params"], **more) if command.outputs else {})
        inputs.update(_function(command.inputs)(kwargs["params"], **more) if command.inputs else {})
        fsutil.check_stage_paths(folders, files, inputs, file_folders)
    # the lock before any work (a second run on the same outputs is refused at once, not after its reading),
    # output files included (evaluate and real write only a metrics file); the stage's own atomic_dirs finds
    # it held; a swap an earlier run left committed is finished here
    with fsutil.output_lock([*folders.values(), *files.values()]):
        for final in folders.values():
            for action in fsutil.recover(final):
                logging.getLogger("flexid").warning("%s: %s", final, action)
        if command.workers is not None:
            from pipeline import parallel

            kwargs["workers"] = parallel.resolve(args.workers, args.ray_address)
        if command.runs_stages:
            kwargs["run_stage"] = run_stage
        result = _function(command.call)(**kwargs)
    if command.prints:
        print("\n".join(result))


def _declared_paths(command: Command, args: argparse.Namespace) -> tuple[dict[str, Path], ...]:
    """The output folders, output files, inputs and folders receiving files (--plots) the command line names
    (Arg.role), by option."""
    folders, files, inputs, file_folders = {}, {}, {}, {}
    for arg in command.args:
        value = getattr(args, arg.dest, None)
        if arg.role is None or value is None:
            continue
        for index, item in enumerate(value if isinstance(value, list) else [value]):
            key = arg.flag if not isinstance(value, list) else f"{arg.flag}[{index}]"
            roles = {"in": inputs, "out": folders, "out-file": files, "out-files": file_folders}
            roles[arg.role][key] = Path(item)
    if command.metrics is not None:
        files["--metrics"] = Path(args.metrics)
    if command.params is not None:
        inputs["--params"] = Path(args.params)
    return folders, files, inputs, file_folders


def _add_command(sub: argparse._SubParsersAction, command: Command) -> None:
    formatter = argparse.RawDescriptionHelpFormatter if command.raw_description else None
    parser = sub.add_parser(
        command.name,
        help=command.help,
        description=command.description,
        formatter_class=formatter or argparse.ArgumentDefaultsHelpFormatter,
    )
    args = list(command.args)
    if command.metrics is not None:
        metrics = path("--metrics", config.METRICS_DIR / command.metrics, "metrics JSON")
        # a stage: --params and --metrics first; one with its own --params among its arguments (evaluate): last
        args = [metrics, *args] if command.params is not None else [*args, metrics]
    if command.params is not None:
        parser.add_argument("--params", type=Path, default=config.PARAMS, help=command.params)
    for arg in args:
        _add_arg(parser, arg)
    if command.workers is not None:
        _add_workers(parser, command.workers)
    parser.set_defaults(func=lambda args: _invoke(command, args))


def _add_group(sub: argparse._SubParsersAction, group: Group) -> None:
    parser = sub.add_parser(group.name, help=group.help, description=group.description)
    inner = parser.add_subparsers(dest=group.name, required=True, metavar=group.metavar)
    for command in group.commands:
        _add_command(inner, command)
    for module in group.add_cli:
        importlib.import_module(module).add_cli(inner)


def build_parser() -> argparse.ArgumentParser:
    from pipeline.bench import BENCH
    from pipeline.sweep import SWEEP

    parser = argparse.ArgumentParser(
        prog="flexid",
        description=(
            "flexid: system identification of flexible and teleoperated manipulators. Each subcommand is a "
            "stage of the DVC pipeline (run them all with `dvc repro`); `flexid STAGE --help` explains one."
        ),
    )
    parser.add_argument("--version", action="version", version=f"flexid {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True, metavar="STAGE")
    for command in STAGES:
        _add_command(sub, command)
    _add_group(sub, BENCH)
    _add_group(sub, SWEEP)
    return parser


def run_stage(argv: Sequence[str]) -> None:
    """Run one command from the words after `flexid` in this process (a sweep trial's stages); a refusal
    raises its FlexidError to the caller."""
    args = build_parser().parse_args(list(argv))
    args.func(args)


def _pin_hash_seed() -> None:
    """Run with PYTHONHASHSEED=0, re-executing once if needed. lerobot writes meta/stats.json in the order of
    a set of feature names, which follows the interpreter's hash seed: without this, the same params give the
    same values but different bytes, and every DVC hash downstream changes."""
    if os.environ.get("PYTHONHASHSEED") != "0":
        os.environ["PYTHONHASHSEED"] = "0"
        os.execv(sys.executable, [sys.executable, "-m", "pipeline.cli", *sys.argv[1:]])


def main(argv: list[str] | None = None) -> int:
    # first of all: a SIGTERM from here on unwinds like Ctrl-C (temporary outputs are removed), also during
    # start-up, which would otherwise end the process at once (exit -15) with nothing cleaned up
    if threading.current_thread() is threading.main_thread():
        fsutil.interrupt_on_sigterm()
    if argv is None:  # the console script; calls from Python (tests) pass their arguments and are not re-run
        _pin_hash_seed()
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        from pipeline import logs
        from pipeline.lerobot_io.writer import offline_environment

        logs.setup(args.verbose)
        if args.command != "publish":
            offline_environment()  # no stage but publish reaches the network, whatever the environment says
    except KeyboardInterrupt:
        print("flexid: interrupted during start-up; nothing was written", file=sys.stderr)
        return 130
    try:
        return _run(args)
    finally:
        _shut_down_workers()
        for left in fsutil.remove_own_temporaries():  # one a destructor wrote into after the error
            logging.getLogger("flexid").debug("removed %s at exit", left)
        if argv is None and threading.current_thread() is threading.main_thread():
            fsutil.ignore_late_signals()


def _run(args: argparse.Namespace) -> int:
    try:
        args.func(args)
    except FlexidError as error:
        logging.getLogger("flexid").debug("details", exc_info=True)
        print(f"flexid {args.command}: error: {error}", file=sys.stderr)
        return error.exit_code
    except KeyboardInterrupt as interrupt:
        what = str(interrupt) or "SIGINT"
        interrupt.__traceback__ = None  # its frames hold the writers whose destructors still write files
        fsutil.remove_own_temporaries()
        print(
            f"flexid {args.command}: interrupted ({what}); every output is the previous one or the new one "
            "complete, and temporary folders were removed",
            file=sys.stderr,
        )
        return 130
    except OSError as error:
        if error.errno != errno.ENAMETOOLONG:
            raise
        print(
            f"flexid {args.command}: error: {error.filename}: a name in this path is longer than the "
            f"filesystem allows ({fsutil.NAME_MAX} bytes per component); shorten it",
            file=sys.stderr,
        )
        return 2
    return 0


def _shut_down_workers() -> None:
    """Stop the Ray instance this process started (its raylet, GCS and agents) with the driver, also after an
    error or an interrupt, instead of leaving it to an exit hook that a second signal can cut short."""
    ray = sys.modules.get("ray")
    if ray is not None and ray.is_initialized():
        with contextlib.suppress(Exception):
            ray.shutdown()


if __name__ == "__main__":
    sys.exit(main())
