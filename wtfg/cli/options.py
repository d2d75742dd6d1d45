"""Config dataclasses as command-line options: one ``--option`` per field, with its default and help."""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Iterable, Mapping


def flag(name: str) -> str:
    """``--the-flag`` of a field ``the_flag``."""
    return "--" + name.replace("_", "-")


def add_output_arguments(parser: argparse.ArgumentParser, default: str | None, *, quiet: bool = True,
                         help: str | None = None) -> None:
    """The output options of a command that writes a folder: ``--out`` (``default``) and, with a progress
    bar, ``--quiet``."""
    parser.add_argument("--out", default=default, help=help or "output folder (default: %(default)s)")
    if quiet:
        parser.add_argument("--quiet", action="store_true", help="no progress bar")


def add_config_arguments(parser: argparse.ArgumentParser, config_cls, choices: dict | None = None,
                         skip: Iterable[str] = ()) -> list[str]:
    """One ``--option`` per field of a config dataclass, with its default and help; returns the fields added.

    ``choices`` maps a field name to the values its option accepts; fields in ``skip`` (options the
    command already has, such as ``--seed``) are left out and keep their defaults.
    """
    choices, skip = choices or {}, set(skip)
    added = []
    for f in dataclasses.fields(config_cls):
        if f.name in skip:
            continue
        help_ = f.metadata.get("help", "")
        if f.type in (bool, "bool"):
            parser.add_argument(flag(f.name), action=argparse.BooleanOptionalAction, default=f.default, help=help_)
        else:
            type_name = f.type if isinstance(f.type, str) else f.type.__name__
            kind = {"int": int, "float": float, "str": str}.get(type_name, str)
            parser.add_argument(flag(f.name), type=kind, default=f.default, choices=choices.get(f.name),
                                help=f"{help_} (default: %(default)s)")
        added.append(f.name)
    return added


def config_from_args(config_cls, args: argparse.Namespace):
    """The config whose fields the parsed ``args`` hold (fields the command left out keep their defaults)."""
    return config_cls(**{f.name: getattr(args, f.name) for f in dataclasses.fields(config_cls)
                         if hasattr(args, f.name)})


def add_config_groups(parser: argparse.ArgumentParser, configs: Mapping[str, type], skip: Iterable[str] = ()) -> None:
    """The options of every config group of a task, each group under its own heading."""
    taken = set(skip)
    for group, cls in configs.items():
        section = parser.add_argument_group(f"{group} options", (cls.__doc__ or "").strip().splitlines()[0])
        taken |= set(add_config_arguments(section, cls, skip=taken))


def configs_from_args(configs: Mapping[str, type], args: argparse.Namespace, skip: Iterable[str] = ()) -> dict:
    """``{group: config}`` from parsed ``args`` (fields named in ``skip`` keep their defaults)."""
    skip = set(skip)
    out = {}
    for group, cls in configs.items():
        out[group] = cls(**{f.name: getattr(args, f.name) for f in dataclasses.fields(cls)
                            if f.name not in skip and hasattr(args, f.name)})
        skip |= {f.name for f in dataclasses.fields(cls)}
    return out
