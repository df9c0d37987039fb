"""The exploration simulator, its episode loops and its Gymnasium environment."""

from deepexplore.sim.env import ExplorationEnv, InvalidActionError
from deepexplore.sim.episode import EpisodeResult, make_explorer, play_episode
from deepexplore.sim.explorer import Explorer, InvalidMoveError, MoveResult, reachable_free

__all__ = ["EpisodeResult", "ExplorationEnv", "Explorer", "InvalidActionError", "InvalidMoveError", "MoveResult",
           "make_explorer", "play_episode", "reachable_free"]
