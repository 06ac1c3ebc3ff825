"""The ``offenc-bench`` command line: one module per command in this package, each with an
``add_parser(commands)`` (its arguments) and a ``command(registry, args) -> int`` (what it does), and the
dispatch table :data:`COMMANDS` that names them in the order ``--help`` lists them.

Bad input (a suite error, an unknown plugin or scheme, a bad ``--set``, a missing data folder, a
checkpoint of another configuration) prints one message naming the file, the field and the fix, and
exits with status 2 before any work starts.
"""

from __future__ import annotations

import argparse
import errno
import os
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path

# Set before anything imports pygame or GitPython (through highway-env and rsl-rl): pygame's `dummy`
# video driver renders black frames, and GitPython refuses to import where no git binary is found.
os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
os.environ.setdefault("GIT_PYTHON_REFRESH", "quiet")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

from rich.markup import escape  # noqa: E402

from offenc_bench.cli import (  # noqa: E402
    check_plugin,
    export_onnx,
    make_videos,
    plan,
    plugins,
    pretrain,
    probe_curve,
    report,
    routes,
    run,
    smoke,
    submit,
    validate,
    verify,
)
from offenc_bench.cli.common import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_USAGE, console  # noqa: E402
from offenc_bench.locking import OutputBusyError  # noqa: E402
from offenc_bench.plugins import PluginError, build_registry, get_registry  # noqa: E402
from offenc_bench.pretrain.checkpoints import CheckpointError  # noqa: E402
from offenc_bench.results.atomic import OutputError, check_output_file, check_output_folder  # noqa: E402
from offenc_bench.suite.errors import SuiteError  # noqa: E402
from offenc_bench.usage import UsageError  # noqa: E402

#: Every command, by name, in the order ``offenc-bench --help`` lists them.
COMMANDS = {
    "run": run, "plan": plan, "check-plugin": check_plugin, "validate": validate, "pretrain": pretrain,
    "make-videos": make_videos, "export-onnx": export_onnx, "probe-curve": probe_curve, "submit": submit,
    "report": report, "verify": verify, "smoke": smoke, "plugins": plugins, "routes": routes,
}


def build_parser() -> argparse.ArgumentParser:
    """The whole command line: one subcommand per entry of :data:`COMMANDS`."""
    parser = argparse.ArgumentParser(
        prog="offenc-bench",
        description="Score offline-trained video encoders x heads x RL algorithms on driving routes.",
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in COMMANDS.values():
        module.add_parser(commands)
    return parser


#: The errors that say the disk (or the user's quota) is full.
DISK_FULL = (errno.ENOSPC, errno.EDQUOT)


def main(argv: Sequence[str] | None = None) -> int:
    """The console script. Every warning prints as one readable line (ours: the message; another
    library's: its category, message and where it was raised), never with Python's source-line dump.
    Ctrl-C ends with one line and exit 130: finished runs are kept, and the same command resumes."""

    def show(message, category, filename, lineno, file=None, line=None) -> None:
        text = " ".join(str(message).split())
        if not (issubclass(category, UserWarning) and "offenc_bench" in str(filename)):
            text = f"{category.__name__}: {text} ({Path(str(filename)).name}:{lineno})"
        console.print(f"[yellow]warning:[/] {escape(text)}", highlight=False)

    with warnings.catch_warnings():  # restores the previous hook on return
        warnings.showwarning = show
        try:
            return _main(argv)
        except KeyboardInterrupt:
            console.print("[red]interrupted[/]; rerun the same command to resume (finished work is kept)",
                          highlight=False)
            return EXIT_INTERRUPTED
        except OSError as err:
            if err.errno not in DISK_FULL:
                raise
            where = f" writing {err.filename}" if err.filename else ""
            console.print(f"[red]error:[/] the disk is full ({escape(err.strerror or str(err))}{escape(where)}); "
                          "free space (or give --out a folder on another disk) and run the same command "
                          "again: finished work is kept and an interrupted run resumes from its last saved "
                          "state", highlight=False)
            return EXIT_FAILED


def _main(argv: Sequence[str] | None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "plugins":  # the one command that must work when plugins clash: it diagnoses them
        return plugins.command(build_registry(strict=False), args)
    try:
        registry = get_registry()
    except PluginError as err:
        console.print(f"[red]error:[/] {escape(str(err))} (`offenc-bench plugins` lists what is installed)",
                      highlight=False)
        return EXIT_USAGE
    for failure in registry.failures:
        console.print(f"[yellow]warning:[/] plugin {failure.plugin!r} from {failure.distribution} "
                      f"failed to load: {escape(str(failure.error))}", highlight=False)
    try:
        _check_outputs(args)  # before any work: a run must not train for an hour, then fail to save
        return COMMANDS[args.command].command(registry, args)
    except (SuiteError, UsageError, CheckpointError, OutputError, OutputBusyError) as err:
        console.print(f"[red]error:[/] {escape(str(err))}", highlight=False)
        return EXIT_USAGE


#: the output each command writes: a folder, or a file
_OUTPUT_FOLDERS = {"run": "out", "verify": "out", "smoke": "out", "report": "out", "make-videos": "out", "submit": "leaderboard",
                   "routes": "png"}
_OUTPUT_FILES = {"pretrain": "out", "export-onnx": "out"}


def _check_outputs(args: argparse.Namespace) -> None:
    """Raise :class:`OutputError` when the command's output location cannot be written."""
    if getattr(args, "check_only", False):
        return
    folder = _OUTPUT_FOLDERS.get(args.command)
    if folder and getattr(args, folder, None) is not None:
        check_output_folder(getattr(args, folder), f"--{folder}")
    file = _OUTPUT_FILES.get(args.command)
    if file and getattr(args, file, None) is not None:
        check_output_file(getattr(args, file), f"--{file}")


if __name__ == "__main__":
    sys.exit(main())
