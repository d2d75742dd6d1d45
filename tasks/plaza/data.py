"""Loading and validating the Plaza datasets (``gtsam/Data/Plaza{1,2}_.mat``).

The ``.mat`` holds ``DR`` (odometry: time [s], distance travelled [m], heading change [rad]),
``DRp`` (the dataset's own dead-reckoned path: time, x, y, θ), ``TD`` (ranges: time, sensor id,
beacon id, range [m]), ``TL`` (beacons: id, x, y) and ``GT`` (ground truth: time, x, y, θ).

Conventions found by checking the data: ``DRp``'s heading is the running sum of ``DR``'s heading
changes, and the midpoint model of :class:`wtfg.factors.PlanarOdometry` reproduces Plaza2's
``DRp`` path to within 5 cm over the whole run (Plaza1's ``DRp`` path was integrated with a
heading that drifts away from its own heading column, so no model of ``DR`` reproduces it).
``GT``'s heading is not usable as ground truth: Plaza1's equals ``DRp``'s, Plaza2's is offset by
about π and then drifts. Only ground-truth *positions* are used.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

NAMES = ("Plaza1", "Plaza2")


def data_dir() -> Path:
    """The ``Data`` folder of the installed gtsam wheel."""
    import gtsam

    return Path(os.path.dirname(gtsam.__file__)) / "Data"


@dataclass(frozen=True)
class PlazaDataset:
    """One Plaza dataset, validated, arrays sorted by time.

    Attributes:
        name: ``"Plaza1"``, ``"Plaza2"`` or the file stem.
        path: the file it was read from.
        odometry: ``(N, 3)`` time, distance, heading change.
        ranges: ``(M, 4)`` time, sensor id, beacon id, range (stably sorted by time).
        beacons: beacon id → ``(2,)`` surveyed position.
        ground_truth: ``(K, 4)`` time, x, y, θ (θ in the dataset's own, unusable convention).
        dead_reckoning: ``(K, 4)`` the dataset's ``DRp``.
    """

    name: str
    path: str
    odometry: np.ndarray
    ranges: np.ndarray
    beacons: dict
    ground_truth: np.ndarray
    dead_reckoning: np.ndarray

    @property
    def start_time(self) -> float:
        return float(self.dead_reckoning[0, 0])

    @property
    def start_pose(self) -> np.ndarray:
        """``(x, y, θ)`` at the start: ground-truth position, odometry heading."""
        return self.dead_reckoning[0, 1:4].copy()

    @property
    def duration(self) -> float:
        return float(max(self.odometry[-1, 0], self.ranges[-1, 0] if len(self.ranges) else 0) - self.start_time)

    def truth_at(self, t) -> np.ndarray:
        """Ground-truth position ``(…, 2)`` at absolute times ``t`` (linear interpolation)."""
        gt = self.ground_truth
        return np.stack((np.interp(t, gt[:, 0], gt[:, 1]), np.interp(t, gt[:, 0], gt[:, 2])), axis=-1)

    def prefix(self, seconds: float) -> PlazaDataset:
        """The first ``seconds`` of the dataset (odometry, ranges and ground truth)."""
        end = self.start_time + float(seconds)
        keep = lambda a: a[a[:, 0] <= end]  # noqa: E731
        odo = keep(self.odometry)
        if len(odo) == 0:
            raise ValueError(f"{self.name}: no odometry in the first {seconds} s")
        return replace(self, odometry=odo, ranges=keep(self.ranges),
                       ground_truth=self.ground_truth[: np.searchsorted(self.ground_truth[:, 0], end) + 2],
                       dead_reckoning=self.dead_reckoning[: len(odo) + 1])


    def drop_ranges(self, fraction: float, seed: int = 0) -> PlazaDataset:
        """The dataset with a random ``fraction`` of its ranges removed (sensor dropout), seeded."""
        if not 0.0 <= fraction < 1.0:
            raise ValueError(f"drop_ranges: fraction must lie in [0, 1), got {fraction}")
        keep = np.random.default_rng(seed).random(len(self.ranges)) >= fraction
        return replace(self, ranges=self.ranges[keep])


def resolve(name_or_path: str | os.PathLike) -> Path:
    """``"Plaza1"``/``"Plaza2"`` → the file in the gtsam wheel; anything else is a path."""
    s = os.fspath(name_or_path)
    if s in NAMES:
        return data_dir() / f"{s}_.mat"
    return Path(s)


def _matrix(mat: dict, key: str, cols: int, path: Path, what: str) -> np.ndarray:
    if key not in mat:
        raise ValueError(f"{path}: not a Plaza dataset: no '{key}' ({what}) variable "
                         f"(found {sorted(k for k in mat if not k.startswith('__'))})")
    try:
        a = np.asarray(mat[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{path}: '{key}' ({what}) is not a numeric matrix") from None
    if a.ndim != 2 or a.shape[1] != cols or a.shape[0] == 0:
        raise ValueError(f"{path}: '{key}' ({what}) must be a non-empty N×{cols} matrix, got shape {a.shape}")
    if not np.isfinite(a).all():
        bad = int(np.argwhere(~np.isfinite(a))[0, 0])
        raise ValueError(f"{path}: '{key}' ({what}) has a NaN or infinite value in row {bad}")
    return a


def load_plaza(name_or_path: str | os.PathLike = "Plaza1") -> PlazaDataset:
    """Load and validate a Plaza ``.mat`` file.

    Args:
        name_or_path: ``"Plaza1"``, ``"Plaza2"`` (the files of the gtsam wheel) or a path.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: the file is not a readable, complete Plaza dataset; the message names the
            file and the problem.
    """
    path = resolve(name_or_path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such dataset file (expected Plaza1, Plaza2 or a path to a Plaza .mat)")
    import scipy.io

    try:
        mat = scipy.io.loadmat(path)
    except Exception as err:  # noqa: BLE001 - scipy raises many kinds on a corrupt or truncated file
        raise ValueError(f"{path}: cannot read it as a MATLAB .mat file (corrupt or truncated?): "
                         f"{type(err).__name__}: {err}") from None
    odo = _matrix(mat, "DR", 3, path, "odometry")
    drp = _matrix(mat, "DRp", 4, path, "dead reckoning")
    td = _matrix(mat, "TD", 4, path, "ranges")
    tl = _matrix(mat, "TL", 3, path, "beacons")
    gt = _matrix(mat, "GT", 4, path, "ground truth")
    if np.any(np.diff(odo[:, 0]) <= 0):
        row = int(np.argmax(np.diff(odo[:, 0]) <= 0)) + 1
        raise ValueError(f"{path}: odometry times are not strictly increasing (row {row})")
    if np.any(np.diff(gt[:, 0]) <= 0):
        raise ValueError(f"{path}: ground-truth times are not strictly increasing")
    if len(drp) != len(odo) + 1:
        raise ValueError(f"{path}: DRp has {len(drp)} rows, expected one more than DR's {len(odo)}")
    if np.any(odo[:, 1] < 0):
        raise ValueError(f"{path}: negative travelled distance in odometry row {int(np.argmax(odo[:, 1] < 0))}")
    if np.any(td[:, 3] <= 0):
        raise ValueError(f"{path}: non-positive range in row {int(np.argmax(td[:, 3] <= 0))}")
    beacons = {int(i): np.array([x, y]) for i, x, y in tl}
    if len(beacons) != len(tl):
        raise ValueError(f"{path}: 'TL' lists a beacon id twice")
    unknown = sorted(set(td[:, 2].astype(int).tolist()) - set(beacons))
    if unknown:
        raise ValueError(f"{path}: ranges to beacons {unknown} that 'TL' does not list (known: {sorted(beacons)})")
    td = td[np.argsort(td[:, 0], kind="stable")]
    name = path.stem.rstrip("_")
    return PlazaDataset(name, str(path), odo, td, dict(sorted(beacons.items())), gt, drp)
