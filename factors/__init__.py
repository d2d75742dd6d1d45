"""The interconnection library shared by the tasks (imported as ``wtfg.factors``)."""

from wtfg.factors.action_state import Displacement, Velocity
from wtfg.factors.bias import BiasedMeasurement, GaussMarkov
from wtfg.factors.direct import DirectMeasurement
from wtfg.factors.distance import BeamRange, Distance, RangeBearing2D
from wtfg.factors.frames import Abs2Rel2D, Abs2Rel3D
from wtfg.factors.grasp import GraspLikelihood, GraspPointDistance
from wtfg.factors.kinematics import PandaKinematics
from wtfg.factors.likelihood import LikelihoodFromDistance
from wtfg.factors.obstacles import SmoothedBoxDistance, box_signed_distance, smoothed_box_distance
from wtfg.factors.occupancy import (
    GridCell,
    MaskedGridObservation,
    bernoulli_entropy,
    cell_centres,
    expected_map_entropy,
)
from wtfg.factors.planar import BeaconRange, PlanarOdometry
from wtfg.factors.switching import SwitchedCoupling

__all__ = [
    "Abs2Rel2D",
    "Abs2Rel3D",
    "BeaconRange",
    "BeamRange",
    "BiasedMeasurement",
    "DirectMeasurement",
    "Displacement",
    "Distance",
    "GaussMarkov",
    "GraspLikelihood",
    "GraspPointDistance",
    "GridCell",
    "LikelihoodFromDistance",
    "MaskedGridObservation",
    "PandaKinematics",
    "PlanarOdometry",
    "RangeBearing2D",
    "SmoothedBoxDistance",
    "SwitchedCoupling",
    "Velocity",
    "bernoulli_entropy",
    "box_signed_distance",
    "cell_centres",
    "expected_map_entropy",
    "smoothed_box_distance",
]
