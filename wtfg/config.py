"""Configuration at the edges: dataclass fields that carry their command-line help."""

from __future__ import annotations

from dataclasses import field


def option(default, help: str):
    """A dataclass field with a default and the help text ``wtfg``'s command line shows for it."""
    return field(default=default, metadata={"help": help})
