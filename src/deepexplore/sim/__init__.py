"""The exploration simulator and its Gymnasium environment."""

from deepexplore.sim.explorer import Explorer, InvalidMoveError, MoveResult, reachable_free

__all__ = ["Explorer", "InvalidMoveError", "MoveResult", "reachable_free"]
