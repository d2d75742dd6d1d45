"""Task 3: the multi-robot pressure-plate puzzle (ground robots + quadrotor, pymunk).

Module map:

* :mod:`~wtfg.tasks.pressure_plate.layout` — the two rooms, the door gap, a seeded layout.
* :mod:`~wtfg.tasks.pressure_plate.stage` — the internal stage machine and the team reward (D.3).
* :mod:`~wtfg.tasks.pressure_plate.env` — the PettingZoo ``ParallelEnv`` on the shared planar
  pymunk world, LiDAR and grid sensor (:mod:`wtfg.tasks.planar`); the door open exactly while a
  plate is pressed.
* :mod:`~wtfg.tasks.pressure_plate.graph` — the AICON graph: the shared sub-builders, unchanged,
  plus the door state and four D.3 goals per ground robot.
* :mod:`~wtfg.tasks.pressure_plate.driver` — the environment's readings under the graph's names.
* :mod:`~wtfg.tasks.pressure_plate.expert` — the E.3 assignment rules, a path labeller.
* :mod:`~wtfg.tasks.pressure_plate.knn` — the KNN baseline's features and classifier.
* :mod:`~wtfg.tasks.pressure_plate.policies` — AICON (steepest path), the expert, KNN.
* :mod:`~wtfg.tasks.pressure_plate.metrics` — stage fraction, success, episode length.
* :mod:`~wtfg.tasks.pressure_plate.config` — the options (no simulator behind them).
* :mod:`~wtfg.tasks.pressure_plate.task` — the :class:`wtfg.task.Task` declaration (``wtfg run``,
  ``demos``, ``train``, ``eval``, ``evidence`` are generated from it).
* :mod:`~wtfg.tasks.pressure_plate.episodes` — its episodes: driver, graph, policies, metrics,
  the figure's trace, the demonstrations' rows.
* :mod:`~wtfg.tasks.pressure_plate.plots`, :mod:`~wtfg.tasks.pressure_plate.evidence` — the figure,
  ``wtfg evidence pressure-plate``.
"""
