"""The point-robot demo (``wtfg demo``, and the ``demo`` task of ``wtfg run/eval/train``).

Modules: :mod:`~wtfg.tasks.demo.point_robot` (the world, its graph, ``wtfg demo``),
:mod:`~wtfg.tasks.demo.task` (its :class:`wtfg.task.Task`), :mod:`~wtfg.tasks.demo.training`.
"""
