"""Task 1: heterogeneous multi-robot search (quadrotor + ground robot, pymunk).

Modules: :mod:`~wtfg.tasks.search.task` (its :class:`wtfg.task.Task`: ``wtfg run/demos/train/eval/
evidence/estimate search``), :mod:`~wtfg.tasks.search.config` (the options, no simulator behind
them), :mod:`~wtfg.tasks.search.episodes` (its episodes on wtfg's runner),
:mod:`~wtfg.tasks.search.layout`, :mod:`~wtfg.tasks.search.env` (the PettingZoo env),
:mod:`~wtfg.tasks.search.driver`, :mod:`~wtfg.tasks.search.graph`, :mod:`~wtfg.tasks.search.tsp`,
:mod:`~wtfg.tasks.search.policies`, :mod:`~wtfg.tasks.search.modulated` (the task factor),
:mod:`~wtfg.tasks.search.training`, :mod:`~wtfg.tasks.search.metrics`,
:mod:`~wtfg.tasks.search.consistency`, :mod:`~wtfg.tasks.search.evidence`, :mod:`~wtfg.tasks.search.plots`.
The pymunk world, the LiDAR, the grid sensor and the reusable sub-builders it shares with the
pressure plate are in :mod:`wtfg.tasks.planar`.
Nothing is imported here, so ``wtfg --help`` stays fast.
"""
