"""The pymunk world of the 2-D tasks: a walled arena, colliding disc robots, static discs.

Shared by the search and pressure-plate environments. Bodies are velocity controlled
(holonomic): each step the commanded velocity is written to the body and pymunk resolves the
contacts with the walls, the obstacles and the other robots. A robot that must not collide (the
quadrotor) is a body without shapes, moved by the same integrator and clamped to the arena.

Collision categories (``pymunk.ShapeFilter``): walls and obstacles are :data:`SOLID`, ground
robots :data:`ROBOT`, sensed-but-passable entities (targets, plates) :data:`MARKER` (pymunk
sensor shapes: no contact forces, but ray casts see them).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SOLID, ROBOT, MARKER = 0b001, 0b010, 0b100


@dataclass(frozen=True)
class Arena:
    """An axis-aligned rectangular arena ``[low, high]²`` (metres)."""

    low: float = -1.0
    high: float = 1.0

    def __post_init__(self):
        if not self.high > self.low:
            raise ValueError(f"arena: high ({self.high}) must exceed low ({self.low})")

    @property
    def size(self) -> float:
        """Side length [m]."""
        return self.high - self.low

    def clamp(self, p: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """``p`` ``(..., 2)`` clamped to the arena shrunk by ``margin``."""
        return np.clip(p, self.low + margin, self.high - margin)


class PlanarWorld:
    """A pymunk space holding an :class:`Arena`'s walls, static discs and velocity-driven robots.

    Args:
        arena: the bounds.
        dt: the control period [s]; :meth:`step` advances the physics by it.
        substeps: physics substeps per control step (contacts stay stiff at larger ``dt``).
    """

    def __init__(self, arena: Arena, dt: float, substeps: int = 4):
        import pymunk

        if dt <= 0 or substeps < 1:
            raise ValueError(f"PlanarWorld: need dt > 0 and substeps >= 1, got dt={dt}, substeps={substeps}")
        self._pm = pymunk
        self.arena, self.dt, self.substeps = arena, float(dt), int(substeps)
        self.space = pymunk.Space()
        self.space.gravity = (0.0, 0.0)
        self.space.collision_slop = 1e-4  # pymunk's default (0.1) is meant for pixels; here units are metres
        self.robots: dict[str, object] = {}
        self.flyers: dict[str, object] = {}
        self.markers: dict[object, str] = {}
        lo, hi, t = arena.low, arena.high, 0.25  # thick walls just outside the arena: nothing tunnels through
        for a, b in (((lo - t, lo - t), (hi + t, lo - t)), ((hi + t, lo - t), (hi + t, hi + t)),
                     ((hi + t, hi + t), (lo - t, hi + t)), ((lo - t, hi + t), (lo - t, lo - t))):
            self.add_segment(a, b, radius=t)

    def _filter(self, category: int):
        return self._pm.ShapeFilter(categories=category)

    def add_segment(self, a, b, radius: float = 0.0):
        """A static wall segment from ``a`` to ``b``, ``radius`` thick (solid: robots collide, LiDAR sees it)."""
        seg = self._pm.Segment(self.space.static_body, tuple(map(float, a)), tuple(map(float, b)), radius)
        seg.filter = self._filter(SOLID)
        seg.friction = 0.0
        self.space.add(seg)
        return seg

    def add_obstacle(self, centre, radius: float):
        """A static solid disc."""
        c = self._pm.Circle(self.space.static_body, float(radius), tuple(map(float, centre)))
        c.filter = self._filter(SOLID)
        c.friction = 0.0
        self.space.add(c)
        return c

    def add_marker(self, name: str, centre, radius: float):
        """A passable disc (sensor shape) that ray casts report by ``name`` (a target, a plate)."""
        c = self._pm.Circle(self.space.static_body, float(radius), tuple(map(float, centre)))
        c.sensor = True
        c.filter = self._filter(MARKER)
        self.space.add(c)
        self.markers[c] = name
        return c

    def remove_marker(self, shape) -> None:
        """Take a marker out of the world (a collected target)."""
        self.space.remove(shape)
        self.markers.pop(shape, None)

    def add_robot(self, name: str, position, radius: float):
        """A colliding, velocity-driven disc robot."""
        pm = self._pm
        body = pm.Body(1.0, pm.moment_for_circle(1.0, 0, radius))
        body.position = tuple(map(float, position))
        shape = pm.Circle(body, float(radius))
        shape.filter = self._filter(ROBOT)
        shape.friction = 0.0
        self.space.add(body, shape)
        self.robots[name] = body
        return body

    def add_flyer(self, name: str, position):
        """A non-colliding, velocity-driven robot (no shape), clamped to the arena."""
        self.flyers[name] = np.array(position, dtype=float)

    def position(self, name: str) -> np.ndarray:
        """``(2,)`` true position of a robot."""
        if name in self.flyers:
            return self.flyers[name].copy()
        p = self.robots[name].position
        return np.array([p.x, p.y])

    def velocity(self, name: str) -> np.ndarray:
        """``(2,)`` true velocity of a robot (a flyer's over the last step, after clamping)."""
        if name in self.flyers:
            return getattr(self, "_flyer_v", {}).get(name, np.zeros(2)).copy()
        v = self.robots[name].velocity
        return np.array([v.x, v.y])

    def step(self, velocities: dict[str, np.ndarray]) -> None:
        """Command every robot's velocity ``(2,)`` [m/s] and advance one control period."""
        for name, body in self.robots.items():
            v = np.asarray(velocities.get(name, np.zeros(2)), dtype=float)
            body.velocity = (float(v[0]), float(v[1]))
            body.angular_velocity = 0.0
        h = self.dt / self.substeps
        for _ in range(self.substeps):  # the contacts take velocity away within the control period
            self.space.step(h)
        self._flyer_v = {}
        for name, p in self.flyers.items():
            v = np.asarray(velocities.get(name, np.zeros(2)), dtype=float)
            new = self.arena.clamp(p + self.dt * v)
            self._flyer_v[name] = (new - p) / self.dt
            self.flyers[name] = new
        for body in self.robots.values():  # a contact that tunnelled past a wall is put back
            p = np.array([body.position.x, body.position.y])
            q = self.arena.clamp(p)
            if not np.array_equal(p, q):
                body.position = (float(q[0]), float(q[1]))


def checked_velocities(actions: dict, agents, spaces: dict) -> dict[str, np.ndarray]:
    """Every agent's velocity from an env's ``actions`` (``(2,)`` each, zero where absent), clipped to its
    action space; a wrong shape or a non-finite value raises ``ValueError`` naming the agent."""
    v = {}
    for agent in agents:
        a = np.asarray(actions.get(agent, np.zeros(2)), dtype=float).reshape(-1)
        if a.shape != (2,) or not np.isfinite(a).all():
            raise ValueError(f"action of '{agent}' must be a finite (2,) velocity, got {a}")
        v[agent] = np.clip(a, spaces[agent].low, spaces[agent].high)
    return v
