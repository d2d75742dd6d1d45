"""Reusable sub-builders of the 2-D multi-robot AICON graphs (search, pressure plate).

Each function adds one module of appendix F's graphs to a :class:`wtfg.Graph` and returns the
names it created; none holds a task constant (bounds, grid, radii, noises and name prefixes
are arguments). The search graph (:mod:`wtfg.tasks.search.graph`) is assembled from them, and
the pressure-plate graph reuses them unchanged:

* :func:`add_localisation` — a robot's self-localisation: velocity action, position sensor,
  position estimator moved by the action (drone / ground robot position).
* :func:`add_occupancy_mapping` — the quadrotor's map: its cell estimator (driven by its
  action and tied to its position), the ``G²`` occupancy estimator fed by the grid sensor, and
  the "minimise map uncertainty" goal.
* :func:`add_cross_robot_targets` — drone-side world-frame estimates of entities (targets,
  plates, obstacles) from the quadrotor's sightings (offset from its own position estimate).
* :func:`add_abs2rel_framing` — a ground robot's own-frame estimate of each world entity,
  moved by its action and tied to the world estimate and its position (Abs2Rel): the channel
  through which what the drone saw reaches the ground robot as a gradient.
* :func:`add_lidar_fixes` — LiDAR sightings of entities read into those relative estimates.
* :func:`add_fixed_distance_goals` — one "fixed distance to target" goal per relative estimate.

Two goal costs go with them: :func:`fixed_distance_cost` (the target goals') and
:func:`clearance_cost` (the obstacles' "keep clear" goals).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from wtfg.factors import Abs2Rel2D, BiasedMeasurement, DirectMeasurement, GaussMarkov, Velocity
from wtfg.factors.occupancy import GridCell, MaskedGridObservation, cell_centres, expected_map_entropy

from wtfg.components import Action, Goal, RecursiveEstimator, Sensor
from wtfg.graph import Graph


def add_localisation(graph: Graph, robot: str, *, action: str, sensor: str, dt: float, speed: float,
                     sensor_std: float, start=(0.0, 0.0), start_std: float = 1.0,
                     process_std: float = 0.01, cross_covariances: bool = False,
                     bounds: tuple[float, float] | None = None, margin: float = 0.0) -> dict[str, str]:
    """A robot's velocity action, position sensor and position estimator.

    Adds ``Action(action, 2, ±speed)`` (unless present), ``Sensor(sensor, 2)``, the estimator
    ``robot`` (2-D position, :class:`wtfg.factors.Velocity` process: the action & state
    connection; ``bounds``, ``margin``: it stops at the arena's walls) and the position connection
    ``{robot}_position_fix``.
    """
    if action not in graph:
        graph.add(Action(action, 2, low=-speed, high=speed))
    graph.add(
        Sensor(sensor, 2, sensor_std**2),
        RecursiveEstimator(robot, 2, (list(start), [start_std**2] * 2),
                           Velocity(action, dt, bounds=bounds, margin=margin),
                           process_noise=process_std**2, cross_covariances=cross_covariances),
        DirectMeasurement(f"{robot}_position_fix", robot, sensor, 2),
    )
    return {"estimator": robot, "action": action, "sensor": sensor}


def add_occupancy_mapping(graph: Graph, *, position: str, action: str, dt: float, low: float, high: float,
                          size: int, reach: float, value_std: float = 0.1, block_cells: int = 25,
                          prefix: str = "map", goal: str = "minimise_map_uncertainty") -> dict[str, object]:
    """The drone cell estimator, the occupancy map estimators and the map-uncertainty goal.

    The ``size²`` cells are held by ``ceil(size² / block_cells)`` estimators of consecutive
    cells (row-major bands), each updated by one batched grid connection; the goal reads them
    all. One estimator per cell would cost ``size²`` GTSAM updates a step, one for the whole
    grid a dense ``size² × size²`` elimination (``benchmarks/bench_search.py`` measures both).

    Args:
        position: the quadrotor's position estimator (from :func:`add_localisation`).
        action: its velocity action.
        low, high, size: the grid, ``size × size`` cells over ``[low, high]²``.
        reach: the sensing radius [m] (the goal kernel's radius).
        value_std: std of a cell reading (0/1 occupancy).
        block_cells: cells per occupancy estimator.
        prefix: names: ``{prefix}_cell``, ``{prefix}_occupancy_{b}``, sensors ``{prefix}_seen``
            and ``{prefix}_values`` (``size²`` each), connections ``{prefix}_cell_of_position``
            and ``{prefix}_grid_{b}``.

    Returns:
        the names: ``cell``, ``occupancy`` (a tuple of the block estimators), ``seen``,
        ``values``, ``goal``.
    """
    if block_cells < 1:
        raise ValueError(f"add_occupancy_mapping: block_cells must be >= 1, got {block_cells}")
    s = (high - low) / size
    n = size * size
    cell, seen, values = f"{prefix}_cell", f"{prefix}_seen", f"{prefix}_values"
    centres = cell_centres(size)
    rho = reach / s
    starts = list(range(0, n, block_cells))
    blocks = tuple(f"{prefix}_occupancy_{b}" for b in range(len(starts)))

    def cost(c, *occ):
        return expected_map_entropy(torch.cat([o.mean for o in occ]), c.mean, centres, rho)

    graph.add(
        Sensor(seen, n, exact=True),
        Sensor(values, n, value_std**2),
        RecursiveEstimator(cell, 2, ([size / 2] * 2, [float(size) ** 2] * 2), Velocity(action, dt, gain=1.0 / s),
                           process_noise=(0.01 / s) ** 2),
        GridCell(f"{prefix}_cell_of_position", cell, position, low=low, size=s),
    )
    for b, (name, start) in enumerate(zip(blocks, starts)):
        k = min(block_cells, n - start)
        graph.add(
            RecursiveEstimator(name, k, ([0.5] * k, [0.25] * k), process_noise=1e-4, lag=1),
            MaskedGridObservation(f"{prefix}_grid_{b}", name, seen, values, k, start=start),
        )
    graph.add(Goal(goal, (cell, *blocks), cost))
    return {"cell": cell, "occupancy": blocks, "seen": seen, "values": values, "goal": goal}


def add_cross_robot_targets(graph: Graph, entities: Sequence[str], *, observer: str, sighting_std: float,
                            centre=(0.0, 0.0), prior_std: float = 1.0, process_std: float = 1e-4,
                            cross_covariances: bool = False) -> dict[str, str]:
    """A world-frame estimator per entity, fed by the observer's sighting ``z = p_entity - p_observer``.

    For each name ``e``: estimator ``e`` (prior ``centre`` ± ``prior_std``), sensor
    ``{e}_sighting`` (2-D offset) and the connection ``{e}_sighted`` (Abs2Rel2D with the sighting
    as the relative point, updating ``e`` only). Returns ``{entity: sensor}``.
    """
    sensors = {}
    for e in entities:
        sensors[e] = f"{e}_sighting"
        graph.add(
            Sensor(sensors[e], 2, sighting_std**2),
            RecursiveEstimator(e, 2, (list(centre), [prior_std**2] * 2), process_noise=process_std**2,
                               cross_covariances=cross_covariances),
            Abs2Rel2D(f"{e}_sighted", sensors[e], observer, e, updates=(e,)),
        )
    return sensors


def add_abs2rel_framing(graph: Graph, entities: Sequence[str], *, robot: str, action: str, dt: float,
                        prefix: str, prior_std: float = 2.0, process_std: float = 0.01,
                        cross_covariances: bool = False) -> dict[str, str]:
    """A robot-frame estimate ``{prefix}_{e}`` of each world entity ``e``.

    The relative point moves against the robot's velocity (``Velocity(action, dt, gain=-1)``,
    the target & action connection) and is tied to the world estimate and the robot's
    position by ``{prefix}_{e}_frame`` (Abs2Rel2D: the cross-robot target estimate connection).
    Returns ``{entity: relative estimator}``.
    """
    rel = {}
    for e in entities:
        rel[e] = f"{prefix}_{e}"
        graph.add(
            RecursiveEstimator(rel[e], 2, ([0.0, 0.0], [prior_std**2] * 2), Velocity(action, dt, gain=-1.0),
                               process_noise=process_std**2, cross_covariances=cross_covariances),
            Abs2Rel2D(f"{rel[e]}_frame", rel[e], robot, e),
        )
    return rel


def add_lidar_fixes(graph: Graph, relatives: dict[str, str], *, std: float, prefix: str, bias_std: float = 0.0,
                    bias_steps: float = 100.0, bias_radial_std: float = 0.0, radial_offset: float = 0.0,
                    cross_covariances: bool = False) -> dict[str, str]:
    """A sensor ``{prefix}_{e}`` per entity (its robot-frame position from a LiDAR hit) read into
    the relative estimate. Returns ``{entity: sensor}``.

    ``bias_std > 0``: the fix also carries an error that repeats from fix to fix (the angular bin
    of a ray-cast), a :class:`wtfg.factors.GaussMarkov` bias estimator ``{prefix}_{e}_bias`` of that
    std and time constant ``bias_steps``, read through :class:`wtfg.factors.BiasedMeasurement` and
    considered, not estimated; ``std`` is then the white part of the fix's error.
    ``bias_radial_std > 0``: that bias lives in the frame of the fix's own bearing, the ray's
    (``BiasedMeasurement(frame="reading")``), with std ``bias_radial_std`` along the line of sight and
    ``bias_std`` across it, and
    ``radial_offset`` is the error's known mean along the line of sight (a fix placed beyond the
    target's centre on average).
    """
    if radial_offset and not bias_radial_std > 0:
        raise ValueError("add_lidar_fixes: radial_offset is a mean along the line of sight, which needs the bias in "
                         "the bearing frame: give bias_radial_std > 0 as well")
    sensors = {}
    for e, r in relatives.items():
        sensors[e] = f"{prefix}_{e}"
        graph.add(Sensor(sensors[e], 2, std**2))
        if bias_std > 0:
            process = GaussMarkov(bias_steps)
            bias = f"{sensors[e]}_bias"
            stds = [bias_radial_std, bias_std] if bias_radial_std > 0 else [bias_std] * 2
            graph.add(RecursiveEstimator(bias, 2, ([0.0, 0.0], [v**2 for v in stds]), process,
                                         process_noise=[process.stationary_noise(v) for v in stds],
                                         cross_covariances=cross_covariances),
                      BiasedMeasurement(f"{sensors[e]}_fix", r, bias, sensors[e], 2,
                                        frame="reading" if bias_radial_std > 0 else "world",
                                        offset=[radial_offset, 0.0]))
        else:
            graph.add(DirectMeasurement(f"{sensors[e]}_fix", r, sensors[e], 2))
    return sensors


def fixed_distance_cost(distance: float, eps: float) -> Callable:
    """``g(x_rel) = ½ log(ε² + (‖x_rel‖ - d*)²)``: minimal at the distance ``d*``.

    Its gradient has magnitude ``|r - d*| / (ε² + (r - d*)²) ≈ 1 / |r - d*|``: the nearer
    target pulls harder, which is what makes the largest gradient a good choice (Max-Grad).
    """

    def cost(rel, *_):
        r = torch.sqrt((rel.mean * rel.mean).sum() + 1e-12)
        return 0.5 * torch.log(eps**2 + (r - distance) ** 2)

    return cost


def clearance_cost(clearance: float) -> Callable:
    """``g(x_rel) = ½ max(0, d_c - ‖x_rel‖)²``: zero beyond the clearance ``d_c``."""

    def cost(rel, *_):
        r = torch.sqrt((rel.mean * rel.mean).sum() + 1e-12)
        return 0.5 * torch.clamp(clearance - r, min=0.0) ** 2

    return cost


def add_fixed_distance_goals(graph: Graph, relatives: dict[str, str], worlds: dict[str, str] | None = None, *,
                             distance: float = 0.0, eps: float = 0.05, seen_std: float = 0.2,
                             gate: tuple[str, Callable] | None = None, prefix: str = "reach") -> dict[str, str]:
    """One goal ``{prefix}_{e}`` per relative estimate (see :func:`fixed_distance_cost`).

    Available once the entity has been seen: the world estimate ``worlds[e]`` (default the
    entity's own name) has a position std below ``seen_std``. ``gate = (estimator, fn)`` adds a
    further condition ``fn(belief, index)`` (e.g. "not collected yet"), ``index`` the entity's
    position in ``relatives``. Returns ``{entity: goal}``.
    """
    worlds = worlds or {e: e for e in relatives}
    goals = {}
    cost = fixed_distance_cost(distance, eps)
    for k, (e, r) in enumerate(relatives.items()):
        goals[e] = f"{prefix}_{e}"
        inputs = (r, worlds[e]) + ((gate[0],) if gate is not None else ())

        def available(rel, world, *extra, k=k):  # tensor ops only: vmappable over a BatchedGraph's copies
            seen = torch.sqrt(torch.diagonal(world.cov).max()) < seen_std
            return seen if gate is None else seen & torch.as_tensor(gate[1](extra[0], k), dtype=torch.bool)

        graph.add(Goal(goals[e], inputs, cost, available))
    return goals
