"""The ``wtfg`` command line: the only room of wtfg that knows every part.

The commands that take a task (``run``, ``demos``, ``train``, ``eval``, ``evidence``,
``estimate``) are generated from the registered :class:`wtfg.task.Task` s (:mod:`wtfg.cli.tasks`);
``replay``, ``recover`` and ``figures`` are the core's own (:mod:`wtfg.cli.core`); a task may add commands
of its own (:attr:`wtfg.task.Task.commands`: the demo's ``wtfg demo``). Building the
parser reads the task declarations only: no simulator is imported until a command runs.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from wtfg.cli.options import add_config_arguments, config_from_args

__all__ = ["add_config_arguments", "build_parser", "config_from_args", "main"]


def build_parser() -> argparse.ArgumentParser:
    from wtfg import __version__
    from wtfg.cli import core, tasks

    parser = argparse.ArgumentParser(
        prog="wtfg",
        description="wtfg: world/task factorization for robot learning. The world factor is an AICON graph "
        "(recursive estimators on GTSAM joined by active interconnections); the task factor modulates "
        "its gradient paths.",
    )
    parser.add_argument("--version", action="version", version=f"wtfg {__version__}")
    parser.add_argument("--debug", action="store_true", help="show the full traceback of a failure (it is one "
                        "line naming the problem and the fix otherwise)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    from wtfg.task import tasks_with

    for task in tasks_with("commands").values():  # a task's own commands (the demo's `wtfg demo`)
        task.commands(sub)
    core.add_replay(sub)
    core.add_recover(sub)
    tasks.add_estimate(sub)
    tasks.add_run(sub)
    tasks.add_demos(sub)
    tasks.add_train(sub)
    tasks.add_eval(sub)
    core.add_figures(sub)
    tasks.add_evidence(sub)
    return parser


EXPECTED = (OSError, ValueError, EOFError, RuntimeError)
"""What a command may fail with for a reason the user can fix (bad options, files, folders): one line, exit 2.

Anything else is a bug and keeps its traceback.
"""


def output_folder(args) -> Path | None:
    """The folder a parsed command writes into: its ``out_folder(args)`` hook, else ``--out``, else none."""
    hook = getattr(args, "out_folder", None)
    if hook is not None:
        return hook(args)
    out = getattr(args, "out", None)
    return Path(out) if out else None


def main(argv: list[str] | None = None) -> int:
    """Run one ``wtfg`` command; returns its exit code.

    Expected failures (:data:`EXPECTED`) end in one line on stderr naming the problem and the fix,
    exit code 2; Ctrl-C ends with the resume hint, exit code 130; ``--debug`` shows the traceback
    instead. A command that writes into a folder holds it (:func:`wtfg.outdir.claim`) while it runs.
    """
    from wtfg.outdir import claim

    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    name = " ".join(str(p) for p in (args.command, getattr(args, "task", None)) if p)
    out = None
    try:
        out = output_folder(args)
        if out is None:
            return args.func(args)
        with claim(out, f"wtfg {name}"):
            return args.func(args)
    except KeyboardInterrupt:
        if args.debug:
            raise
        where = f" (what is written in {out} is intact)" if out is not None else ""
        print(f"\nwtfg {name}: interrupted{where}; rerun the same command to resume", file=sys.stderr)
        return 130
    except EXPECTED as err:
        if args.debug:
            raise
        print(f"wtfg {name}: {_message(err)}", file=sys.stderr)
        return 2


def _message(err: BaseException) -> str:
    if isinstance(err, OSError) and err.filename and err.strerror:  # the bare OS error names no fix
        return f"{err.filename}: {err.strerror}"
    return str(err) or type(err).__name__


if __name__ == "__main__":
    sys.exit(main())
