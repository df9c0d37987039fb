"""The engine's bookkeeping of its goals: the blacklist, explore_lite's progress timeout on each
goal chosen of late, the arrival rule (a goal the robot reached that its scans did not clear),
and where the robot has stood still since when (the stalled rule that tells a robot that does
not move from an explored map). :class:`GoalWatch` judges; the engine acts on its verdicts.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from deepexplore.online.engine_config import EngineConfig
from deepexplore.sensing.occupancy import PlanningFrame

#: How much closer (metres) the robot must get to its goal to count as progress (SLAM poses jitter).
PROGRESS_M = 0.1
#: Seconds a robot may stand at its goal (within one planning cell) while it stays a goal: its
#: scans from there did not clear the frontier, so waiting out progress_timeout gains nothing.
#: Twice gmapping's map_update_interval (5 s), so that a map with the last scans in it can come.
ARRIVED_S = 10.0
#: Decisions a goal's progress record outlives its last choice by. A planner that alternates
#: between goals (the nearest frontier seen from the robot's node flips as the robot passes the
#: midpoint between two nodes) re-chooses each every other decision; with one record per goal
#: that flip would restart the timeout at every decision and the robot would drive between them
#: for ever. Three keeps such records alive and lets a goal left for good be forgotten.
TRACK_DECISIONS = 3


@dataclass
class _Track:
    goal: tuple[float, float]
    best: float
    since: float
    last: int  # the engine's update count when this goal was last chosen
    arrived: float | None = None


class GoalWatch:
    """The blacklist (``blacklist_m``: goals in metres, map frame), the progress records of the
    goals chosen in the last ``TRACK_DECISIONS`` decisions (``tracks``), where the robot stands
    still and since when, and why the last goal was blacklisted (``last_cause``). Lengths are
    judged against the planning cell the caller passes (the frame changes with the grid)."""

    def __init__(self, config: EngineConfig) -> None:
        self.config = config
        self.reset()

    def reset(self) -> None:
        """Forget every goal and the blacklist."""
        self.blacklist_m: list[tuple[float, float]] = []
        self.tracks: list[_Track] = []  # progress records of the recently chosen goals
        # Where the robot stands and since when (it moved less than PROGRESS_M since then), and
        # why the last goal was blacklisted: "stalled" (the robot stood still through the goal's
        # whole progress_timeout), "timeout" (it moved, not towards the goal), "arrived" (it
        # stood at the goal, which its scans did not clear) or "external" (blacklist()).
        self.still_at: tuple[float, float] | None = None
        self.still_since = 0.0
        self.last_cause = ""

    def note_pose(self, xy: tuple[float, float], now: float) -> None:
        """The robot is at ``xy`` at ``now``: it stands still there unless it moved PROGRESS_M."""
        if self.still_at is None or math.hypot(xy[0] - self.still_at[0], xy[1] - self.still_at[1]) > PROGRESS_M:
            self.still_at, self.still_since = xy, now

    def blacklisted(self, cells: np.ndarray, frame: PlanningFrame) -> np.ndarray:
        """Which of the (M, 2) planning cells lie within blacklist_radius of a blacklisted goal."""
        if not self.blacklist_m or len(cells) == 0:
            return np.zeros(len(cells), dtype=bool)
        xy = frame.world_of_cells(cells)
        pts = np.asarray(self.blacklist_m)
        near = np.hypot(xy[:, None, 0] - pts[None, :, 0], xy[:, None, 1] - pts[None, :, 1])
        return (near <= self.config.blacklist_radius).any(axis=1)

    def progress_ok(self, goal: tuple[float, float], d: float, now: float, decision: int, resolution: float) -> bool:
        """explore_lite's progress rule on the path length ``d`` to ``goal``; False when the
        goal is due for the blacklist. ``decision`` is the engine's update count, ``resolution``
        the planning cell (metres): within it the robot is at the goal."""
        if self.config.progress_timeout is None:
            return True
        # A goal reached is kept until it is cleared or blacklisted (blacklist_reached), chosen or not.
        self.tracks = [t for t in self.tracks if decision - t.last <= TRACK_DECISIONS or t.arrived is not None]
        tr = next((t for t in self.tracks
                   if math.hypot(goal[0] - t.goal[0], goal[1] - t.goal[1]) <= resolution + 1e-9), None)
        if tr is None:
            self.tracks.append(_Track(goal, d, now, decision, now if d <= resolution else None))
            return True
        tr.last = decision
        if d <= resolution:
            tr.arrived = now if tr.arrived is None else tr.arrived
        if d < tr.best - PROGRESS_M:
            tr.best, tr.since = d, now
        arrived = tr.arrived is not None and now - tr.arrived >= min(ARRIVED_S, self.config.progress_timeout)
        if arrived or now - tr.since >= self.config.progress_timeout:
            self.tracks.remove(tr)
            self.last_cause = ("arrived" if arrived else "stalled" if self.still_since <= tr.since
                               else "timeout")
            return False
        return True

    def blacklist_reached(self, xy: tuple[float, float], now: float, decision: int, resolution: float,
                          targets_m: Callable[[], np.ndarray]) -> int:
        """Blacklist each goal the robot reached ``ARRIVED_S`` ago that is still a frontier target,
        whether or not the planner still chooses it; forget those that were cleared. Its scans
        from the goal itself, in the maps of those seconds, did not clear it: no scan will (the
        map's edge, a sliver of unknown behind a wall). Without this, a planner that moves on
        from each such goal to the next (the nearest frontier along a row of them) drives
        along them for ever: the arrival rule of ``progress_ok`` only fires while the goal
        is still chosen. ``targets_m`` gives the (M, 2) frontier targets in metres; it is
        called only when a goal is due. Returns how many goals were blacklisted."""
        R = resolution
        for t in self.tracks:  # reached between two decisions, and left for the next goal at once
            if t.arrived is None and math.hypot(xy[0] - t.goal[0], xy[1] - t.goal[1]) <= R + 1e-9:
                t.arrived = now
        wait = min(ARRIVED_S, self.config.progress_timeout)
        due = [t for t in self.tracks if t.arrived is not None and now - t.arrived >= wait]
        if not due:
            return 0
        cells = targets_m()
        added = 0
        for t in due:
            if len(cells) and (np.hypot(cells[:, 0] - t.goal[0], cells[:, 1] - t.goal[1]) <= R + 1e-9).any():
                self.tracks.remove(t)
                self.blacklist_m.append(t.goal)
                self.last_cause = "arrived"
                added += 1
            elif decision - t.last > TRACK_DECISIONS:  # cleared and left: forget it
                self.tracks.remove(t)
            # (still chosen and no frontier cell: progress_ok's own arrival rule judges it)
        return added
