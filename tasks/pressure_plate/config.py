"""The pressure plate's options: the world, the graph, the policies (each field a ``wtfg run pressure-plate`` option).

Plain dataclasses with no simulator behind them, so ``wtfg --help`` reads them without pymunk.
"""

from __future__ import annotations

from dataclasses import dataclass

from wtfg.config import option


@dataclass(frozen=True)
class PressurePlateConfig:
    """The pressure-plate world (each one a ``wtfg run pressure-plate`` option)."""

    robots: int = option(3, "number of ground robots N (>= 1; the puzzle needs N >= 2)")
    obstacles: int = option(0, "number of static obstacles (out-of-distribution sweeps)")
    max_steps: int = option(300, "episode length limit [steps]")
    dt: float = option(0.1, "control period [s]")
    ground_radius: float = option(0.1, "ground robot radius [m]")
    ground_speed: float = option(0.5, "ground robot speed limit [m/s]")
    drone_speed: float = option(1.0, "quadrotor speed limit [m/s]")
    drone_radius: float = option(1.0, "quadrotor sensing radius R [m]")
    grid: int = option(10, "grid cells per side G over the arena")
    lidar_rays: int = option(12, "LiDAR rays")
    lidar_range: float = option(0.6, "LiDAR range [m]")
    plate_radius: float = option(0.15, "pressure-plate radius: a robot whose centre is within it presses [m]")
    goal_radius: float = option(0.3, "goal zone radius [m]")
    goal_reach: float = option(0.45, "a robot is at the goal within this distance of its centre [m]")
    door_width: float = option(0.5, "width of the door gap [m]")
    door_y: float = option(0.0, "y of the door gap's centre [m]")
    wall_thickness: float = option(0.1, "thickness of the central wall [m]")
    obstacle_radius: float = option(0.15, "obstacle radius [m]")
    sensor_noise: float = option(0.01, "std of the quadrotor's position, sightings and door/goal readings [m]")
    ground_noise: float = option(0.01, "std of a ground robot's position sensor [m]")
    hold_steps: int = option(20, "plate-holding reward: paid to one pressing robot for at most this many steps "
                             "per stage (-1: every step, every pressing robot, the paper's D.3 reward, which "
                             "parked robots exploit; see wtfg.tasks.pressure_plate.stage)")

    def check(self) -> None:
        """Raise ``ValueError`` naming any impossible option."""
        from wtfg.tasks.pressure_plate.layout import HIGH
        from wtfg.tasks.pressure_plate.stage import UNLIMITED

        problems = []
        if self.robots < 1:
            problems.append(f"--robots must be >= 1, got {self.robots}")
        for name in ("obstacles", "sensor_noise", "ground_noise"):
            if getattr(self, name) < 0:
                problems.append(f"--{name.replace('_', '-')} must be >= 0, got {getattr(self, name)}")
        for name in ("max_steps", "dt", "ground_radius", "ground_speed", "drone_speed", "drone_radius", "grid",
                     "lidar_rays", "lidar_range", "plate_radius", "goal_radius", "goal_reach", "door_width",
                     "wall_thickness", "obstacle_radius"):
            if getattr(self, name) <= 0:
                problems.append(f"--{name.replace('_', '-')} must be > 0, got {getattr(self, name)}")
        if self.door_width <= 2 * self.ground_radius:
            problems.append(f"--door-width {self.door_width} m is too narrow for a robot of radius "
                            f"{self.ground_radius} m: make it wider than {2 * self.ground_radius} m")
        if abs(self.door_y) + self.door_width / 2 > HIGH - 0.3:
            problems.append(f"--door-y {self.door_y} puts the door gap outside the wall: keep "
                            f"|door_y| + door_width/2 below {HIGH - 0.3} m")
        if self.hold_steps < UNLIMITED:
            problems.append(f"--hold-steps must be >= 0, or {UNLIMITED} for the paper's unlimited holding reward, "
                            f"got {self.hold_steps}")
        if self.robots > 12:
            problems.append(f"--robots {self.robots} do not fit in the left room: at most 12")
        if self.obstacles > 6:
            problems.append(f"--obstacles {self.obstacles}: at most 6 keep the rooms passable")
        if problems:
            raise ValueError("invalid pressure-plate options: " + "; ".join(problems))


@dataclass(frozen=True)
class GraphConfig:
    """Parameters of the pressure-plate graph (each one a ``wtfg run pressure-plate`` option)."""

    target_distance: float = option(0.0, "d_target, the desired distance to a target in the D.3 cost [m]")
    trace_weight: float = option(0.01, "weight of tr(Σ_rel) in the D.3 cost")
    door_offset: float = option(0.05, "the door target lies this far past the gap into the right room [m]")
    seen_std: float = option(0.1, "a plate's goals turn available once its drone-side std is below this [m]")
    lidar_std: float = option(0.05, "std of a LiDAR fix of a plate [m]")
    ground_process_std: float = option(0.02, "std of a ground robot's position process noise per step [m] "
                                       "(a blocked robot moves less than commanded; tuned on the position fixes' NIS)")
    clearance: float = option(0.35, "keep-clear distance from an obstacle's centre [m]")


@dataclass(frozen=True)
class PolicyConfig:
    """Gains of the policies and the KNN baseline's training data (each one a ``wtfg run pressure-plate`` option)."""

    drone_gain: float = option(2000.0, "gain w on the quadrotor's map-goal gradient")
    ground_gain: float = option(20.0, "gain w on a ground robot's gradient")
    clearance_gain: float = option(50.0, "gain on the obstacles' keep-clear gradients")
    knn_k: int = option(5, "neighbours of the KNN baseline")
    knn_episodes: int = option(5, "expert episodes the KNN baseline is trained on (seeds 10^6 + k)")
    knn_demos: str = option("", "KNN: train on this demos.npz (from `wtfg demos pressure-plate`); empty: record "
                            "--knn-episodes expert episodes first")

    def check(self) -> None:
        """Raise ``ValueError`` naming any impossible option."""
        from pathlib import Path

        if self.knn_k < 1 or self.knn_episodes < 1:
            raise ValueError(f"--knn-k and --knn-episodes must be >= 1, got {self.knn_k} and {self.knn_episodes}")
        if self.knn_demos and not Path(self.knn_demos).is_file():
            raise ValueError(f"--knn-demos {self.knn_demos}: no such file (record one with "
                             "`wtfg demos pressure-plate`)")
