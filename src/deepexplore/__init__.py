"""deepexplore: deep-RL robot exploration on informative graphs (Cao et al., RA-L 2024)."""

__version__ = "0.1.0"
