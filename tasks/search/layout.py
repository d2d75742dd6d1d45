"""Random placement of the entities of a 2-D task: separated points, solvable obstacle fields."""

from __future__ import annotations

import math

import numpy as np

_HEX_DENSITY = math.pi / (2 * math.sqrt(3))  # densest packing of equal discs in the plane


def max_separated(side: float, separation: float) -> int:
    """An upper bound on how many points of a square of side ``side`` keep ``separation`` apart.

    Discs of radius ``separation/2`` around the points are disjoint and lie in the square grown
    by ``separation/2`` on each side; no packing of equal discs beats the hexagonal density.
    """
    if separation <= 0:
        return math.inf
    grown = (side + separation) ** 2
    return int(_HEX_DENSITY * grown / (math.pi * (separation / 2) ** 2))


def place_points(rng: np.random.Generator, count: int, low: float, high: float, separation: float,
                 keep_clear: list[tuple[np.ndarray, float]] = (), *, what: str = "targets",
                 candidates: int = 64, restarts: int = 50) -> np.ndarray:
    """``(count, 2)`` points uniform in ``[low, high]²``, pairwise at least ``separation`` apart and
    at least ``r`` from each ``(centre, r)`` of ``keep_clear``.

    Sequential placement with up to ``candidates`` draws per point and ``restarts`` full restarts;
    raises ``ValueError`` naming the counts when they do not fit.
    """
    if count < 0:
        raise ValueError(f"the number of {what} must be >= 0, got {count}")
    if high <= low:
        raise ValueError(f"no room to place {what}: the placement region [{low}, {high}] is empty")
    bound = max_separated(high - low, separation)
    if count > bound:
        raise ValueError(
            f"{count} {what} cannot keep {separation} m apart in [{low:.2f}, {high:.2f}]² (at most {bound} fit "
            "even in the densest packing): ask for fewer or lower the separation"
        )
    clear = [(np.asarray(c, dtype=float), float(r)) for c, r in keep_clear]
    for _ in range(restarts):
        pts: list[np.ndarray] = []
        for _ in range(count):
            cand = rng.uniform(low, high, size=(candidates, 2))
            ok = np.ones(candidates, dtype=bool)
            for p in pts:
                ok &= ((cand - p) ** 2).sum(1) >= separation**2
            for c, r in clear:
                ok &= ((cand - c) ** 2).sum(1) >= r**2
            if not ok.any():
                break
            pts.append(cand[int(np.argmax(ok))])
        if len(pts) == count:
            return np.array(pts).reshape(count, 2)
    raise ValueError(
        f"could not place {count} {what} {separation} m apart in [{low:.2f}, {high:.2f}]² after {restarts} "
        "attempts: ask for fewer (or fewer obstacles) or lower the separation"
    )


def placement_boxes(config) -> tuple[tuple[float, float], tuple[float, float]]:
    """``((low, high), (low, high))``: the square ``[low, high]²`` in which
    :func:`wtfg.tasks.search.env.sample_layout` places the targets and the ground robot (uniformly, kept
    apart), and the one of the quadrotor's start."""
    from wtfg.tasks.planar.world import Arena

    arena = Arena()
    edge = max(config.target_radius, config.ground_radius) + 0.02
    return (arena.low + edge, arena.high - edge), (arena.low + 0.1, arena.high - 0.1)


def layout_std(config) -> dict[str, float]:
    """Per-axis std [m] of the start positions :func:`wtfg.tasks.search.env.sample_layout` draws, uniform in their boxes
    (``width / √12``; the separation is neglected): ``target``, ``ground``, ``quadrotor`` and
    ``relative`` (a target's offset from the ground robot, ``√2 ·`` that of a target)."""
    (low, high), (qlow, qhigh) = placement_boxes(config)
    s = (high - low) / np.sqrt(12.0)
    return {"target": float(s), "ground": float(s), "quadrotor": float((qhigh - qlow) / np.sqrt(12.0)),
            "relative": float(np.sqrt(2.0) * s)}
