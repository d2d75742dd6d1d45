"""The planar world shared by the 2-D tasks (search, pressure plate).

Modules: :mod:`~wtfg.tasks.planar.world` (the pymunk arena: walls, disc robots, static discs),
:mod:`~wtfg.tasks.planar.lidar` (the ground robots' LiDAR), :mod:`~wtfg.tasks.planar.grid` (the
quadrotor's grid sensor), :mod:`~wtfg.tasks.planar.builders` (the reusable AICON sub-builders and
their goal costs), :mod:`~wtfg.tasks.planar.control` (velocity commands clipped to a speed).
Nothing is imported here, so ``wtfg --help`` stays fast.
"""
