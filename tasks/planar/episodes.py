"""What the 2-D tasks' episodes and task-factor envs share: their graphs built once per world, their driver.

:class:`PlanarEpisodes` is the :class:`wtfg.task.Episodes` base of search and pressure plate
(config groups ``env``, ``graph``, ``policy``; one graph and one driver per configuration, reset
by the loop); :class:`Worlds` builds one graph per robot or target count for the task-factor envs,
which draw a count per episode. A task names its graph builder and driver as ``lazy`` references,
so nothing heavy is imported until an episode runs.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

from wtfg.task import Episodes, Lazy


class PlanarEpisodes(Episodes):
    """Episodes of a 2-D task under ``configs`` (groups ``env``, ``graph``, ``policy``).

    Subclasses set :attr:`build_graph` (``(env config, graph config) → (GraphBuilder, names)``),
    :attr:`driver_class` (``(env, names) → Driver``) and :attr:`env_class` (``(env config) → env``).
    """

    build_graph: ClassVar[Lazy]
    driver_class: ClassVar[Lazy]
    env_class: ClassVar[Lazy]

    def __init__(self, configs):
        super().__init__(configs)
        self.env = self.configs["env"]
        self.graph_config = self.configs["graph"]
        self.policy_config = self.configs["policy"]
        self.env.check()
        self.horizon = self.env.max_steps + 1
        self.dt = self.env.dt
        self._built = self._driver = None

    @property
    def built(self):
        """``(AiconGraph, names)``, built once."""
        if self._built is None:
            g, names = self.build_graph(self.env, self.graph_config)
            self._built = g.build(), names
        return self._built

    @property
    def names(self):
        return self.built[1]

    @property
    def driver(self):
        if self._driver is None:
            self._driver = self.driver_class(self.env_class(self.env), self.names)
        return self._driver

    def graph(self, seed):
        return self.built[0]

    def close(self):
        if self._driver is not None and hasattr(self._driver.env, "close"):
            self._driver.env.close()


class Worlds:
    """``worlds(n) → (env config, AiconGraph, names)`` with ``count`` set to ``n``, each built once.

    Args:
        build_graph: ``(env config, graph config) → (GraphBuilder, names)``.
        base: the env config the counts vary.
        graph_config: the graph's options.
        count: the env config field a world's ``n`` sets (``"targets"``, ``"robots"``).
    """

    def __init__(self, build_graph, base, graph_config, count: str):
        self.build_graph, self.base, self.graph_config, self.count = build_graph, base, graph_config, count
        self._built: dict[int, tuple] = {}

    def __call__(self, n: int):
        if n not in self._built:
            config = dataclasses.replace(self.base, **{self.count: int(n)})
            g, names = self.build_graph(config, self.graph_config)
            self._built[n] = (config, g.build(), names)
        return self._built[n]
