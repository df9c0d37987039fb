"""The exploration simulator and its Gymnasium environment."""

from deepexplore.sim.explorer import Explorer, InvalidMoveError, MoveResult, reachable_free

__all__ = ["Explorer", "InvalidMoveError", "MoveResult", "reachable_free"]

from deepexplore.sim.env import ExplorationEnv, InvalidActionError, pad_observation  # noqa: E402

__all__ += ["ExplorationEnv", "InvalidActionError", "pad_observation"]

