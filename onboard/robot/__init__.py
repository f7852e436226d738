"""Robot knowledge every program shares, pure numpy: topology, the 24 relabelings, orientation
quantities, the selection function and remapping, and the observation/action layout."""

from onboard.robot.layout import (
    ACT_DIM,
    LAYOUT_VERSION,
    OBS_DIM,
    action_to_rest_lengths,
    build_observation,
)
from onboard.robot.orientation import bottom_face, centre_of_mass, signed_volume
from onboard.robot.remap import Remap, candidates, neighbor_tri, same_tri, select
from onboard.robot.state import RobotState
from onboard.robot.symmetry import N_SYM, symmetry_group
from onboard.robot.topology import DELTA, LAMBDA, neutral_nodes, topology

__all__ = [
    "ACT_DIM",
    "DELTA",
    "LAMBDA",
    "LAYOUT_VERSION",
    "N_SYM",
    "OBS_DIM",
    "Remap",
    "RobotState",
    "action_to_rest_lengths",
    "bottom_face",
    "build_observation",
    "candidates",
    "centre_of_mass",
    "neighbor_tri",
    "neutral_nodes",
    "same_tri",
    "select",
    "signed_volume",
    "symmetry_group",
    "topology",
]
