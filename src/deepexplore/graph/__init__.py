"""Graphs over the map: the informative graph the actor reads, the ground-truth graph the critic reads."""

from deepexplore.graph.ground_truth import GroundTruthGraph
from deepexplore.graph.informative import InformativeGraph
from deepexplore.graph.lattice import LatticeGraph, lattice_axes

__all__ = ["GroundTruthGraph", "InformativeGraph", "LatticeGraph", "lattice_axes"]
