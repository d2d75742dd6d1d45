"""The ``wtfg`` command line: the only room of wtfg that knows every part.

The commands that take a task (``run``, ``demos``, ``train``, ``eval``, ``evidence``,
``estimate``) are generated from the registered :class:`wtfg.task.Task` s (:mod:`wtfg.cli.tasks`);
``replay`` and ``figures`` are the core's own (:mod:`wtfg.cli.core`); a task may add commands
of its own (:attr:`wtfg.task.Task.commands`: the demo's ``wtfg demo``). Building the
parser reads the task declarations only: no simulator is imported until a command runs.
"""

from __future__ import annotations

import argparse
import sys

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
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    from wtfg.task import tasks_with

    for task in tasks_with("commands").values():  # a task's own commands (the demo's `wtfg demo`)
        task.commands(sub)
    core.add_replay(sub)
    tasks.add_estimate(sub)
    tasks.add_run(sub)
    tasks.add_demos(sub)
    tasks.add_train(sub)
    tasks.add_eval(sub)
    core.add_figures(sub)
    tasks.add_evidence(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
