"""Sensing: the belief map, the lidar and frontier detection."""

from deepexplore.sensing.belief import FREE, OCCUPIED, UNKNOWN, ground_truth_belief, new_belief
from deepexplore.sensing.frontiers import FrontierMap
from deepexplore.sensing.lidar import scan
from deepexplore.sensing.raycast import segment_clear, segments_clear

__all__ = [
    "FREE",
    "OCCUPIED",
    "UNKNOWN",
    "FrontierMap",
    "ground_truth_belief",
    "new_belief",
    "scan",
    "segment_clear",
    "segments_clear",
]
