"""Task 1: heterogeneous multi-robot search (quadrotor + ground robot, pymunk).

Modules: :mod:`~wtfg.tasks.search.world` (the pymunk arena), :mod:`~wtfg.tasks.search.lidar`,
:mod:`~wtfg.tasks.search.grid` (the drone's grid sensor), :mod:`~wtfg.tasks.search.layout`,
:mod:`~wtfg.tasks.search.env` (the PettingZoo env), :mod:`~wtfg.tasks.search.driver`,
:mod:`~wtfg.tasks.search.builders` (the reusable sub-builders), :mod:`~wtfg.tasks.search.graph`,
:mod:`~wtfg.tasks.search.tsp`, :mod:`~wtfg.tasks.search.policies`, :mod:`~wtfg.tasks.search.metrics`,
:mod:`~wtfg.tasks.search.experiment`, :mod:`~wtfg.tasks.search.demos`, :mod:`~wtfg.tasks.search.plots`.
Nothing is imported here, so ``wtfg --help`` stays fast.
"""
