"""`wtfg run pressure-plate` (and `wtfg demos pressure-plate`): registered by wtfg.cli."""

from __future__ import annotations


def register(run, demos) -> None:
    """Add this task's sub-commands to `wtfg run` and `wtfg demos`."""
