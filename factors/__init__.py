"""The interconnection library shared by the tasks (imported as ``wtfg.factors``)."""

from wtfg.factors.action_state import Displacement, Velocity
from wtfg.factors.direct import DirectMeasurement

__all__ = ["DirectMeasurement", "Displacement", "Velocity"]
