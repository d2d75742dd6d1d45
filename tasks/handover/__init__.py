"""Task 2: bimanual handover over box obstacles (two Franka Pandas, robosuite).

Modules: :mod:`.layout` (table, bases, constants), :mod:`.obstacles` (AABB boxes and their sampling),
:mod:`.objects` (hammer, cylinder, hollow cylinder, wrench), :mod:`.conditions` (the evaluation
conditions of the paper's table ``tab:handover_eval_conditions``), :mod:`.env` (the Gymnasium
environment over robosuite), :mod:`.driver` (simulated sensors for the graph), :mod:`.graph` (the
AICON graph of appendix F.2), :mod:`.candidates` (seven candidate directions per arm, validity mask,
NNLS soft labels), :mod:`.controller` (direction → smoothed, scaled displacement; gripper logic),
:mod:`.expert` (scripted state machine), :mod:`.policies` (steepest AICON and the expert),
:mod:`.learned` and :mod:`.rl` (the LD and RL selectors), :mod:`.direct` (the end-to-end baselines'
flat env), :mod:`.training`, :mod:`.episodes` (the episodes on wtfg's runner), :mod:`.plots`,
:mod:`.evidence`, and :mod:`.task` (the :class:`wtfg.task.Task`: ``wtfg run/demos/train/eval handover``;
its options in :mod:`.config`).
"""
