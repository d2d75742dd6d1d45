"""The search task's options: the world, the graph and the policies' gains (each field a ``wtfg run search`` option).

Plain dataclasses with no simulator behind them, so ``wtfg --help`` reads them without pymunk.
"""

from __future__ import annotations

from dataclasses import dataclass

from wtfg.config import option


@dataclass(frozen=True)
class SearchConfig:
    """The search world (each one a ``wtfg run search`` option)."""

    targets: int = option(5, "number of targets M (>= 1)")
    obstacles: int = option(0, "number of static obstacles (out-of-distribution sweeps)")
    max_steps: int = option(400, "episode length limit [steps]")
    dt: float = option(0.1, "control period [s]")
    separation: float = option(0.2, "minimum separation between entities [m]")
    target_radius: float = option(0.05, "target radius [m]")
    ground_radius: float = option(0.1, "ground robot radius [m]")
    ground_speed: float = option(0.3, "ground robot speed limit [m/s]")
    drone_speed: float = option(2.0, "quadrotor speed limit [m/s]")
    """The paper gives no speeds. Fast enough that the drone sees every target early in an episode,
    so the comparison measures target selection rather than the drone's discovery time (the
    measured sensitivity to this speed is in results/README.md)."""
    drone_radius: float = option(0.5, "quadrotor sensing radius [m]")
    grid: int = option(10, "grid cells per side G")
    lidar_rays: int = option(12, "LiDAR rays")
    lidar_range: float = option(0.3, "LiDAR range [m]")
    obstacle_radius: float = option(0.1, "obstacle radius [m]")
    sensor_noise: float = option(0.01, "std of the quadrotor's position and target sightings [m]")
    ground_noise: float = option(0.01, "std of the ground robot's position sensor [m]")
    grid_flip: float = option(0.0, "probability that the grid sensor misreads a seen cell")
    shaping: float = option(0.0, "weight of the TSP potential shaping (0: off)")

    def check(self) -> None:
        """Raise ``ValueError`` naming any impossible option."""
        problems = []
        if self.targets < 1:
            problems.append(f"--targets must be >= 1, got {self.targets}")
        for name in ("obstacles", "shaping", "sensor_noise", "ground_noise", "grid_flip"):
            if getattr(self, name) < 0:
                problems.append(f"--{name.replace('_', '-')} must be >= 0, got {getattr(self, name)}")
        for name in ("max_steps", "dt", "target_radius", "ground_radius", "ground_speed", "drone_speed",
                     "drone_radius", "grid", "lidar_rays", "lidar_range", "obstacle_radius"):
            if getattr(self, name) <= 0:
                problems.append(f"--{name.replace('_', '-')} must be > 0, got {getattr(self, name)}")
        if self.targets >= 1 and self.separation > 0:
            from wtfg.tasks.search.layout import max_separated

            bound = max_separated(2.0, self.separation) - 1  # the ground robot keeps the separation too
            if self.targets > bound:
                problems.append(f"--targets {self.targets} do not fit: at most {bound} targets (and the ground "
                                f"robot) keep --separation {self.separation} m apart in the 2 m arena")
        if self.grid_flip > 0.5:
            problems.append(f"--grid-flip must be <= 0.5, got {self.grid_flip}")
        if problems:
            raise ValueError("invalid search options: " + "; ".join(problems))

    @property
    def collect_distance(self) -> float:
        """A target is collected when the ground robot's centre comes this close (they touch)."""
        return self.ground_radius + self.target_radius


@dataclass(frozen=True)
class GraphConfig:
    """Parameters of the search graph (each one a ``wtfg run search`` option)."""

    approach_distance: float = option(0.0, "d*, the fixed distance to a target the goals ask for [m]")
    goal_eps: float = option(0.05, "smoothing of the fixed-distance cost [m]")
    seen_std: float = option(0.1, "a target's goal turns available once its drone-side std is below this [m]")
    lidar_std: float = option(0.05, "std of a LiDAR fix of a target (12 rays: 30 degree bins) [m]")
    lidar_bias_std: float = option(0.0, "std of the part of a LiDAR fix's error that repeats while the robot "
                                        "approaches along one bearing (0: none; --lidar-std is then all of it) [m]")
    lidar_bias_steps: float = option(100.0, "time constant of that repeating error [steps]")
    lidar_bias_radial_std: float = option(0.0, "std of that repeating error along the line of sight [m]: > 0 puts it "
                                               "in the bearing frame, --lidar-bias-std then across it (0: isotropic)")
    lidar_radial_offset: float = option(0.0, "known mean of a LiDAR fix's error along the line of sight [m] (the ray "
                                             "meets the rim: the fix never falls short); needs --lidar-bias-radial-std")
    drone_process_std: float = option(0.01, "std of the quadrotor's position process noise per step [m]")
    ground_process_std: float = option(0.01, "std of the ground robot's position process noise per step [m]")
    relative_process_std: float = option(0.01, "std of a ground-frame target's process noise per step [m]")
    target_process_std: float = option(1e-4, "std of a world-frame target's process noise per step [m]")
    cross_covariances: bool = option(False, "track the position estimators' cross-covariances and fold re-used "
                                            "estimates by the consider update (consistent; off: AICON's fold)")
    walls: bool = option(False, "the robots' motion models stop at the arena's walls, as the simulator's robots do")
    layout_priors: bool = option(False, "priors of the positions moment-matched to the layout distribution "
                                        "(off: broad priors, std 1 m; 2 m in the ground frame)")
    clearance: float = option(0.25, "keep-clear distance from an obstacle's centre [m]")


@dataclass(frozen=True)
class PolicyConfig:
    """Gains of the analytical policies (each one a ``wtfg run search`` option)."""

    drone_gain: float = option(2000.0, "gain w on the quadrotor's gradient [m/s per unit gradient]")
    ground_gain: float = option(50.0, "gain w on the ground robot's gradient")
    clearance_gain: float = option(50.0, "gain on the obstacles' keep-clear gradients")


CONSISTENT_ESTIMATION = {
    "cross_covariances": True,
    "walls": True,
    "layout_priors": True,
    "drone_process_std": 1e-5,
    "ground_process_std": 1e-5,
    "relative_process_std": 1e-5,
    "target_process_std": 1e-5,
    "lidar_std": 0.005,
    "lidar_bias_std": 0.023,
}
"""The :class:`GraphConfig` options of consistent search estimators (``wtfg estimate search --consistent``;
measured in results/README.md): re-used estimates folded by the consider update, motion as the
simulator moves the robots (exactly as commanded, stopping at the walls: the process noise is a
numerical floor), priors of the layout distribution and the LiDAR fixes' measured error: on
recorded runs it repeats from fix to fix (lag-1 correlation 0.99), a bias of 0.023 m per axis
per approach plus 0.005 m of white noise, against the nominal 0.05 m taken as white. The bias
model breaks where the fix moves to the next ray (its error then jumps to a new value while the
model holds it): before the quadrotor has sighted a target, the ground robot's LiDAR alone tracks
it, and those fixes' innovations reach NIS 20–90 (gated; results/README.md, "Estimation checks")."""
