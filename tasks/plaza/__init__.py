"""Estimation on real recorded data: the CMU "Plaza" range-only datasets shipped with the gtsam wheel.

A wheeled robot's odometry and ultra-wideband ranges to four surveyed beacons (Djugash et al.).
:mod:`.data` loads and validates a dataset, :mod:`.driver` feeds it into a graph as a
:class:`wtfg.drivers.Driver` (and converts it to an MCAP log), :mod:`.graphs` builds the
localisation and range-only SLAM graphs, :mod:`.batch` the offline GTSAM batch bound and
:mod:`.experiment` the ``wtfg estimate plaza`` run.
"""

from wtfg.tasks.plaza.data import PlazaDataset, load_plaza
from wtfg.tasks.plaza.driver import PlazaDriver, to_mcap

__all__ = ["PlazaDataset", "PlazaDriver", "load_plaza", "to_mcap"]
