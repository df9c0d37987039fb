"""Tests for deepexplore.sensing: the lidar, the Bresenham line check and frontier detection."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from _reference import bresenham_cells
from deepexplore.maps import generate_dungeon
from deepexplore.sensing import (
    FREE,
    OCCUPIED,
    UNKNOWN,
    FrontierMap,
    new_belief,
    scan,
    segment_clear,
    segments_clear,
)
from deepexplore.sensing.lidar import scan_bounds

# --------------------------------------------------------------------------- helpers


def room(h: int, w: int) -> np.ndarray:
    """Free everywhere except a 1-cell wall around the border."""
    free = np.zeros((h, w), dtype=bool)
    free[1:-1, 1:-1] = True
    return free


def dist_from(shape, pos) -> np.ndarray:
    yy, xx = np.mgrid[: shape[0], : shape[1]]
    return np.hypot(xx - pos[0], yy - pos[1])


def do_scan(free, pos, sensor_range=80.0, num_rays=720, max_wall_cells=10, belief=None, reachable=None):
    belief = new_belief(free.shape) if belief is None else belief
    reachable = free if reachable is None else reachable
    n = scan(belief, free, reachable, pos, sensor_range, num_rays, max_wall_cells)
    return belief, n


# --------------------------------------------------------------------------- lidar
class TestLidar:
    def test_nothing_behind_a_thin_wall(self):
        free = room(100, 160)
        free[:, 80] = False  # splits the room in two
        belief, _ = do_scan(free, (40, 50))
        # (The border rows are wall joined to the dividing wall: a ray may run on through them.)
        assert (belief[1:-1, 81:] == UNKNOWN).all(), "cells behind the wall were seen"
        # ... while the robot's own half is well seen.
        assert (belief[10:90, 10:70] == FREE).all()

    @pytest.mark.parametrize("thickness", [2, 3, 6])
    def test_nothing_behind_a_thick_wall(self, thickness):
        free = room(100, 160)
        free[:, 80:80 + thickness] = False
        belief, _ = do_scan(free, (40, 50))
        assert (belief[1:-1, 80 + thickness:] == UNKNOWN).all()
        # Rays straight at the wall cross all of it and mark it.
        assert (belief[45:56, 80:80 + thickness] == OCCUPIED).all()

    def test_very_thick_wall_marked_at_most_max_wall_cells(self):
        free = room(100, 200)
        free[:, 80:130] = False
        belief, _ = do_scan(free, (40, 50), sensor_range=150, max_wall_cells=10)
        assert (belief[1:-1, 80 + 10:] == UNKNOWN).all()
        assert (belief[50, 80:80 + 9] == OCCUPIED).all()

    def test_diagonal_wall_is_not_leaked_through(self):
        # An 8-connected diagonal wall: a 4-connected ray cannot slip between its cells.
        n = 120
        free = room(n, n)
        diag = np.eye(n, dtype=bool)
        free[diag] = False
        robot = (90, 30)  # above the diagonal: x > y
        belief, _ = do_scan(free, robot)
        yy, xx = np.mgrid[:n, :n]
        assert (belief[xx < yy] == UNKNOWN).all(), "a ray leaked through the diagonal wall"
        assert (belief[(xx > yy) & free & (dist_from(free.shape, robot) < 30)] == FREE).all()

    def test_wall_cells_hit_are_occupied(self):
        free = room(100, 160)
        free[:, 80] = False
        robot = (40, 50)
        belief, _ = do_scan(free, robot)
        # The dividing wall facing the robot, within range, is mapped as occupied ...
        assert (belief[20:81, 80] == OCCUPIED).all()
        # ... and so are the border walls near the robot.
        assert (belief[0, 10:71] == OCCUPIED).all()
        assert (belief[99, 10:71] == OCCUPIED).all()
        assert (belief[20:81, 0] == OCCUPIED).all()
        # Occupied marks only where the map is a wall, free marks only where it is free.
        assert not free[belief == OCCUPIED].any()
        assert free[belief == FREE].all()

    @pytest.mark.parametrize("sensor_range,pos", [(80.0, (130, 120)), (25.0, (60, 40)), (37.5, (3, 3))])
    def test_range_respected(self, sensor_range, pos):
        free = np.ones((240, 260), dtype=bool)  # no walls at all: only the range limits
        belief, _ = do_scan(free, pos, sensor_range=sensor_range)
        d = dist_from(free.shape, pos)
        changed = belief != UNKNOWN
        assert changed.any()
        assert not changed[d > sensor_range + 1].any()
        # scan_bounds covers every changed cell.
        x0, x1, y0, y1 = scan_bounds(pos, sensor_range, free.shape)
        ys, xs = np.nonzero(changed)
        assert xs.min() >= x0 and xs.max() <= x1 and ys.min() >= y0 and ys.max() <= y1

    @pytest.mark.parametrize("pos", [(130, 120), (129, 121)])
    def test_full_circle_in_open_room(self, pos):
        free = room(240, 260)
        sensor_range = 80.0
        belief, _ = do_scan(free, pos, sensor_range=sensor_range)
        d = dist_from(free.shape, pos)
        inside = free & (d <= sensor_range - 2)
        assert (belief[inside] == FREE).all()
        # And every quadrant is covered, i.e. the rays really go all the way round.
        for sx, sy in [(1, 1), (1, -1), (-1, 1), (-1, -1)]:
            x, y = pos[0] + sx * 50, pos[1] + sy * 50
            assert belief[y, x] == FREE

    def test_few_rays_leave_gaps(self):
        # A sanity check that the coverage test above can fail: 16 rays do not cover the disc.
        free = room(240, 260)
        pos = (130, 120)
        belief, _ = do_scan(free, pos, num_rays=16)
        inside = free & (dist_from(free.shape, pos) <= 78)
        assert (belief[inside] != FREE).any()

    def test_newly_free_counts_reachable_cells_only(self):
        rng = np.random.default_rng(0)
        free = room(200, 220)
        free[:, 110] = False
        free[90:110, 110] = True  # a door
        reachable = free & (rng.random(free.shape) < 0.6)  # any mask: only it is counted
        belief = new_belief(free.shape)
        total = 0
        for pos in [(50, 100), (80, 40), (150, 100), (150, 100), (200, 180)]:
            before = int(((belief == FREE) & reachable).sum())
            n = scan(belief, free, reachable, pos, 80.0, 720, 10)
            after = int(((belief == FREE) & reachable).sum())
            assert n == after - before
            total += n
        assert total == int(((belief == FREE) & reachable).sum())
        assert 0 < total < int((belief == FREE).sum())

    @pytest.mark.parametrize("seed", [3, 11])
    def test_hidden_pockets_stay_unknown(self, seed):
        # A real layout with free pockets punched into the solid wall mass (at least 3 wall
        # cells from any free cell): scans from many positions never see into a pocket, and
        # every free cell seen is in the robot's own (4-connected) free component.
        gm = generate_dungeon(seed)
        rng = np.random.default_rng(seed)
        solid = ndimage.binary_erosion(~gm.free, iterations=3, border_value=1)
        pockets = solid & (rng.random(gm.shape) < 0.05)
        free = gm.free | pockets
        assert pockets.sum() > 100
        labels, _ = ndimage.label(free)
        belief = new_belief(gm.shape)
        pos = gm.start
        for _ in range(8):
            scan(belief, free, free, pos, 80.0, 720, 10)
            known = np.argwhere(belief == FREE)
            pos = tuple(int(v) for v in known[rng.integers(len(known))][::-1])
        assert (belief[pockets] == UNKNOWN).all()
        seen_labels = np.unique(labels[belief == FREE])
        assert seen_labels.tolist() == [labels[gm.start[1], gm.start[0]]]
        # Known occupied cells lie within max_wall_cells of known free cells.
        near = ndimage.binary_dilation(belief == FREE, iterations=10)
        assert near[belief == OCCUPIED].all()

    def test_known_cells_never_change(self):
        gm = generate_dungeon(5)
        belief = new_belief(gm.shape)
        scan(belief, gm.free, gm.free, gm.start, 80.0, 720, 10)
        snapshot = belief.copy()
        known = np.argwhere(belief == FREE)
        y, x = known[len(known) // 3]
        scan(belief, gm.free, gm.free, (int(x), int(y)), 80.0, 720, 10)
        was_known = snapshot != UNKNOWN
        assert (belief[was_known] == snapshot[was_known]).all()


# --------------------------------------------------------------------------- segment_clear
class TestSegmentClear:
    def test_clear_on_free(self):
        b = np.full((20, 30), FREE, dtype=np.uint8)
        assert segment_clear(b, 2, 3, 25, 17)
        assert segment_clear(b, 25, 17, 2, 3)
        assert segment_clear(b, 5, 5, 5, 5)  # a point

    @pytest.mark.parametrize("blocker", [OCCUPIED, UNKNOWN])
    def test_blocked_in_the_middle(self, blocker):
        b = np.full((20, 30), FREE, dtype=np.uint8)
        b[10, 15] = blocker
        assert not segment_clear(b, 2, 10, 28, 10)  # horizontal through it
        assert not segment_clear(b, 15, 1, 15, 19)  # vertical through it
        assert segment_clear(b, 2, 11, 28, 11)  # the next row is clear

    @pytest.mark.parametrize("blocker", [OCCUPIED, UNKNOWN])
    def test_end_cell_not_checked_start_cell_checked(self, blocker):
        b = np.full((20, 30), FREE, dtype=np.uint8)
        b[10, 20] = blocker
        assert segment_clear(b, 5, 10, 20, 10)  # ends on the blocked cell: clear
        # The same segment the other way starts on it: blocked. The check is not symmetric.
        assert not segment_clear(b, 20, 10, 5, 10)

    def test_end_outside_map_is_not_clear(self):
        b = np.full((20, 30), FREE, dtype=np.uint8)
        assert not segment_clear(b, 5, 5, 40, 5)
        assert not segment_clear(b, 5, 5, 5, -3)

    def test_rounds_float_coordinates(self):
        b = np.full((20, 30), FREE, dtype=np.uint8)
        b[5, 10] = OCCUPIED
        assert not segment_clear(b, 2.2, 4.6, 17.9, 5.4)  # rounds to row 5
        assert segment_clear(b, 2.2, 6.4, 17.9, 6.4)

    def test_matches_reference_walk_on_random_beliefs(self):
        rng = np.random.default_rng(42)
        for trial in range(20):
            h, w = rng.integers(15, 60, size=2)
            b = np.where(rng.random((h, w)) < 0.97, FREE,
                         rng.choice([OCCUPIED, UNKNOWN], size=(h, w))).astype(np.uint8)
            pts = np.stack([rng.integers(0, w, 200), rng.integers(0, h, 200)], axis=1)
            ends = np.stack([rng.integers(0, w, 200), rng.integers(0, h, 200)], axis=1)
            got = segments_clear(b, pts.astype(np.int64), ends.astype(np.int64))
            clear_count = 0
            for (x0, y0), (x1, y1), g in zip(pts, ends, got, strict=True):
                cells = bresenham_cells(int(x0), int(y0), int(x1), int(y1))
                want = all(b[y, x] == FREE for x, y in cells[:-1])
                assert g == want, (trial, x0, y0, x1, y1)
                assert segment_clear(b, x0, y0, x1, y1) == want
                clear_count += want
            assert 0 < clear_count < 200  # both outcomes exercised


# --------------------------------------------------------------------------- frontiers
def block_belief(layout: str, block: int = 4) -> np.ndarray:
    """A belief whose 4 x 4 blocks follow the layout rows ('F' free, 'U' unknown, 'O' occupied)."""
    rows = [r.strip() for r in layout.strip().split("/")]
    code = {"F": FREE, "U": UNKNOWN, "O": OCCUPIED}
    coarse = np.array([[code[c] for c in r] for r in rows], dtype=np.uint8)
    return np.kron(coarse, np.ones((block, block), dtype=np.uint8))


class TestFrontiers:
    @pytest.mark.parametrize("layout,expected", [
        ("UUU/UFU/UUU", []),                       # 8 unknown neighbours: not a frontier
        ("UUU/UFF/UUU", [(4, 4), (8, 4)]),         # 7 and 4 unknown neighbours
        ("FFF/FFF/FFU", []),                       # 1 unknown neighbour each
        ("FFF/FFF/FUU", [(4, 4), (8, 4)]),         # exactly 2
        ("OOO/OFO/OOO", []),                       # occupied neighbours do not count
        ("UUO/UFO/UUO", [(4, 4)]),                 # 5 unknown
        ("FFUUU/FFUUU/FFUUU", [(4, 0), (4, 4), (4, 8)]),   # outside the map counts as known
    ])
    def test_layouts(self, layout, expected):
        fm = FrontierMap(block_belief(layout), 4)
        assert [tuple(p) for p in fm.points().tolist()] == expected
        assert fm.count() == len(expected)

    def test_min_pool_single_cells(self):
        # All free, but one unknown cell in each of blocks (1, 2) and (2, 2): those blocks pool
        # to unknown, and blocks (1, 1) and (2, 1) then have exactly 2 unknown neighbours.
        b = block_belief("FFF/FFF/FFF")
        b[10, 5] = UNKNOWN
        b[9, 11] = UNKNOWN
        fm = FrontierMap(b, 4)
        assert fm.points().tolist() == [[4, 4], [8, 4]]
        assert fm.pooled[2, 1] == UNKNOWN and fm.pooled[2, 0] == FREE
        # One occupied cell in a would-be frontier block makes it occupied, not a frontier.
        b[7, 6] = OCCUPIED
        fm = FrontierMap(b, 4)
        assert fm.points().tolist() == [[8, 4]]
        assert fm.pooled[1, 1] == OCCUPIED

    def test_partial_edge_blocks_are_walls(self):
        # 18 x 13 cells: the last block column (x 16-17) and row (y 12) are cut by the edge.
        b = np.full((13, 18), FREE, dtype=np.uint8)
        b[0:4, :] = UNKNOWN
        fm = FrontierMap(b, 4)
        assert fm.pooled.shape == (4, 5)
        assert (fm.pooled[3, :] == OCCUPIED).all() and (fm.pooled[:, 4] == OCCUPIED).all()
        # Row y=4 blocks see 2-3 unknown blocks above; the cut corner block does not count.
        assert fm.points().tolist() == [[0, 4], [4, 4], [8, 4], [12, 4]]

    def test_points_are_x_y(self):
        # Not symmetric under transposition: a swap of x and y would give (4, 12), (4, 16).
        fm = FrontierMap(block_belief("FFFFF/FFFFF/FFFUU"), 4)
        assert fm.points().tolist() == [[12, 4], [16, 4]]
        assert fm.frontier.shape == (3, 5)

    @staticmethod
    def _random_belief(rng, h, w):
        cb = int(rng.integers(2, 7))  # coarse pattern on a block size that is not the pool's
        coarse = rng.choice(np.array([FREE, UNKNOWN, OCCUPIED], dtype=np.uint8), p=[0.55, 0.35, 0.10],
                            size=(h // cb + 1, w // cb + 1))
        b = np.kron(coarse, np.ones((cb, cb), dtype=np.uint8))[:h, :w].copy()
        noise = rng.random((h, w)) < 0.003
        b[noise] = rng.choice(np.array([FREE, UNKNOWN, OCCUPIED], dtype=np.uint8), size=int(noise.sum()))
        return b

    def test_incremental_update_equals_fresh(self):
        rng = np.random.default_rng(7)
        for trial in range(12):
            h, w = int(rng.integers(20, 90)), int(rng.integers(20, 90))
            block = int(rng.choice([2, 3, 4, 5]))
            belief = self._random_belief(rng, h, w)
            fm = FrontierMap(belief, block)
            for step in range(15):
                x0, y0 = int(rng.integers(0, w)), int(rng.integers(0, h))
                x1 = min(w - 1, x0 + int(rng.integers(0, 30)))
                y1 = min(h - 1, y0 + int(rng.integers(0, 30)))
                patch = self._random_belief(rng, y1 - y0 + 1, x1 - x0 + 1)
                belief[y0:y1 + 1, x0:x1 + 1] = patch
                fm.update(belief, (x0, x1, y0, y1))
                fresh = FrontierMap(belief, block)
                np.testing.assert_array_equal(fm.pooled, fresh.pooled, err_msg=f"{trial}/{step}")
                np.testing.assert_array_equal(fm.frontier, fresh.frontier, err_msg=f"{trial}/{step}")
                np.testing.assert_array_equal(fm.points(), fresh.points())

    def test_stale_update_is_detected(self):
        # The equality test above can fail: changing cells outside the box leaves it stale.
        b = block_belief("FFFF/FFFF/FFFF/FFFF")
        fm = FrontierMap(b, 4)
        b[12:16, 8:16] = UNKNOWN  # blocks (2, 3) and (3, 3)
        fm.update(b, (0, 3, 0, 3))  # wrong box
        assert not np.array_equal(fm.frontier, FrontierMap(b, 4).frontier)
        fm.update(b, (8, 15, 12, 15))  # right box
        np.testing.assert_array_equal(fm.frontier, FrontierMap(b, 4).frontier)

    def test_incremental_along_real_scans(self):
        gm = generate_dungeon(2)
        belief = new_belief(gm.shape)
        scan(belief, gm.free, gm.free, gm.start, 80.0, 720, 10)
        fm = FrontierMap(belief, 4)
        rng = np.random.default_rng(2)
        for _ in range(10):
            known = np.argwhere(belief == FREE)
            y, x = known[rng.integers(len(known))]
            scan(belief, gm.free, gm.free, (int(x), int(y)), 80.0, 720, 10)
            fm.update(belief, scan_bounds((int(x), int(y)), 80.0, gm.shape))
            fresh = FrontierMap(belief, 4)
            np.testing.assert_array_equal(fm.frontier, fresh.frontier)
        assert fm.count() > 0


def test_line_cells_is_the_reference_walk():
    from deepexplore.sensing.raycast import line_cells
    rng = np.random.default_rng(0)
    for _ in range(500):
        x0, y0, x1, y1 = (int(v) for v in rng.integers(-5, 60, 4))
        got = [tuple(map(int, c)) for c in line_cells(x0, y0, x1, y1)]
        assert got == bresenham_cells(x0, y0, x1, y1)
