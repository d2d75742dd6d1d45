"""The handover's environment options, importable without the simulator (``wtfg run handover --help``).

:class:`EnvConfig` is the ``env`` option group of :data:`wtfg.tasks.handover.task.TASK`; the
environment itself (:class:`~wtfg.tasks.handover.env.HandoverEnv`, which re-exports this class)
needs robosuite.
"""

from __future__ import annotations

from dataclasses import dataclass

from wtfg.tasks.handover.layout import HORIZON

from wtfg.config import option


@dataclass(frozen=True)
class EnvConfig:
    """Environment options (each one a ``wtfg run handover`` flag)."""

    condition: str = option("in_distribution", "evaluation condition (see wtfg.tasks.handover.conditions)")
    obstacles: int = option(1, "number of active box obstacles, 1-4 (reference, right, left, overhead)")
    horizon: int = option(HORIZON, "episode step limit at 20 Hz")
    render_offscreen: bool = option(False, "allow off-screen pictures (MuJoCo renderer; needs EGL or OSMesa)")
