"""deepexplore: deep-RL robot exploration on informative graphs (Cao et al., RA-L 2024)."""

import gymnasium as _gym

__version__ = "0.1.0"

# Registered by entry-point string, so importing deepexplore stays cheap.
if "deepexplore/Dungeon-v0" not in _gym.registry:
    _gym.register(id="deepexplore/Dungeon-v0", entry_point="deepexplore.sim.env:ExplorationEnv")
