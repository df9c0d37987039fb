"""Tests for deepexplore.maps: loaders, generator, specs, and their error messages."""

from __future__ import annotations

import csv
import os
import struct
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy import ndimage

from deepexplore.maps import (
    GENERATORS,
    GridMap,
    MapError,
    generate_dungeon,
    list_map_specs,
    load_dungeon_png,
    load_map,
    load_ros_map,
    save_ros_map,
)

SHARED = Path(os.environ.get("DEEPEXPLORE_SHARED", Path(__file__).resolve().parents[2] / "shared"))
DUNGEON = SHARED / "maps" / "dungeon-train"
FREE_RGBA = (195, 195, 194, 255)
WALL_RGBA = (127, 127, 127, 255)
YELLOW_RGBA = (255, 216, 0, 255)


def need_dungeon() -> Path:
    if not (DUNGEON / "1.png").is_file():
        pytest.skip(f"Dungeon maps not available at {DUNGEON}")
    return DUNGEON


def write_dungeon_png(path: Path, marker: tuple[int, int] | None = (48, 32), size=(128, 96)) -> np.ndarray:
    """A 128 x 96 Dungeon-style PNG: wall border, one free room, optional yellow marker."""
    w, h = size
    a = np.empty((h, w, 4), np.uint8)
    a[:] = WALL_RGBA
    a[16:h - 16, 16:w - 16] = FREE_RGBA
    if marker is not None:
        x0, y0 = marker
        a[y0:y0 + 16, x0:x0 + 16] = YELLOW_RGBA
    Image.fromarray(a, "RGBA").save(path)
    return a


def write_yaml(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


def write_pgm(path: Path, values: np.ndarray) -> Path:
    h, w = values.shape
    path.write_bytes(b"P5\n%d %d\n255\n" % (w, h) + values.astype(np.uint8).tobytes())
    return path


def png_header_only(path: Path, width: int, height: int) -> Path:
    """A PNG whose header claims a size; enough for the size check, no big allocation."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    data = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0")) + chunk(b"IEND", b"")
    path.write_bytes(data)
    return path


# ------------------------------------------------------------------------------------------
# Dungeon PNG


def test_real_dungeon_png():
    d = need_dungeon()
    m = load_dungeon_png(d / "1.png")
    assert m.shape == (480, 640)
    assert 30_000 < m.free.sum() < 120_000
    x, y = m.start
    assert m.free[y, x]
    raw = np.asarray(Image.open(d / "1.png").convert("RGBA"))
    assert tuple(raw[y, x]) == YELLOW_RGBA  # inside the yellow square
    x0, y0, x1, y1 = m.meta["marker_bbox"]
    assert (x1 - x0 + 1, y1 - y0 + 1) == (16, 16)
    assert (x, y) == (x0 + 8, y0 + 8) == m.meta["marker_start"]
    # The paper code's rule: 128th marker pixel in row-major order.
    p = load_dungeon_png(d / "1.png", marker_rule="paper")
    assert p.start == (x0 + 15, y0 + 7) == m.meta["paper_start"]
    assert m.name.endswith("1.png")


def test_real_free_counts_match_reference():
    d = need_dungeon()
    ref = SHARED / "reference" / "oracle-train100.csv"
    if not ref.is_file():
        pytest.skip("reference CSV absent")
    with open(ref) as f:
        rows = list(csv.DictReader(f))[:5]
    for row in rows:
        m = load_dungeon_png(d / row["map"])
        assert int(m.free.sum()) == int(row["free_cells"]), row["map"]


def test_synthetic_png_marker_and_override(tmp_path):
    p = tmp_path / "room.png"
    write_dungeon_png(p, marker=(48, 32))
    m = load_dungeon_png(p)
    assert m.shape == (96, 128)
    assert m.start == (56, 40)
    assert m.free[16:80, 16:112].all() and not m.free[:16].any()
    assert m.meta["marker_start"] == (56, 40)
    m2 = load_dungeon_png(p, start=(20, 70))
    assert m2.start == (20, 70) and m2.meta["marker_start"] == (56, 40)
    assert load_map(p).start == (56, 40)


def test_png_alpha_composited_on_white_and_grey_modes(tmp_path):
    a = np.zeros((32, 32, 4), np.uint8)  # fully transparent -> white -> free
    a[:, :16] = WALL_RGBA
    Image.fromarray(a, "RGBA").save(tmp_path / "alpha.png")
    m = load_dungeon_png(tmp_path / "alpha.png", start=(20, 5))
    assert m.free[:, 16:].all() and not m.free[:, :16].any()
    g = np.full((32, 32), 127, np.uint8)
    g[8:24, 8:24] = 151  # grey > 150 is free, 150 is not
    g[8:24, 8] = 150
    Image.fromarray(g, "L").save(tmp_path / "grey.png")
    m = load_dungeon_png(tmp_path / "grey.png", start=(12, 12))
    assert m.free.sum() == 16 * 15


# ------------------------------------------------------------------------------------------
# ROS map_server


def test_ros_round_trip(tmp_path):
    for src in (generate_dungeon(7),
                GridMap(free=np.pad(np.ones((20, 30), bool), 2), start=(5, 4), resolution=0.05,
                        origin=(-10.5, 3.25), name="custom")):
        y = save_ros_map(src, tmp_path / f"m{src.width}.yaml")
        assert y.with_suffix(".pgm").read_bytes().startswith(b"P5")
        back = load_ros_map(y)
        assert np.array_equal(back.free, src.free)
        assert back.start == src.start
        assert back.resolution == src.resolution
        assert back.origin == src.origin
        assert load_map(y).start == src.start


def test_ros_thresholds_and_negate(tmp_path):
    values = np.array([0, 50, 100, 128, 200, 254, 255, 40], np.uint8)
    img = np.repeat(np.repeat(values[None, :], 4, axis=1), 16, axis=0)  # 16 x 32
    write_pgm(tmp_path / "t.pgm", img)
    base = "image: t.pgm\nresolution: 0.1\norigin: [1.0, 2.0, 0.0]\noccupied_thresh: 0.65\nfree_thresh: 0.196\n"
    m = load_ros_map(write_yaml(tmp_path / "t.yaml", base + "negate: 0\n"), start=(21, 0))
    # p = (255 - v) / 255: free if p < 0.196 -> v in {254, 255}; 200/128/100 unknown -> occupied
    assert m.free[0].reshape(8, 4)[:, 0].tolist() == [False, False, False, False, False, True, True, False]
    assert m.meta["unknown_cells"] == 3 * 4 * 16
    assert m.resolution == 0.1 and m.origin == (1.0, 2.0)
    n = load_ros_map(write_yaml(tmp_path / "n.yaml", base + "negate: 1\n"), start=(0, 0))
    # negate: p = v / 255 -> free if v < 50 (0 and 40); 50 gives 0.19608 > 0.196
    assert n.free[0].reshape(8, 4)[:, 0].tolist() == [True, False, False, False, False, False, False, True]
    # the image keeps its orientation: row 0 of the array is the top row of the file
    img2 = np.zeros((16, 16), np.uint8)
    img2[0, :] = 254
    write_pgm(tmp_path / "top.pgm", img2)
    t = load_ros_map(write_yaml(tmp_path / "top.yaml", "image: top.pgm\nresolution: 1\norigin: [0, 0, 0]\n"))
    assert t.free[0].all() and not t.free[1:].any()
    assert t.start[1] == 0  # default start: nearest free cell to the centre


def test_ros_default_start_largest_component(tmp_path):
    img = np.zeros((40, 40), np.uint8)
    img[18:22, 18:22] = 254  # small pocket at the centre
    img[2:10, 2:38] = 254  # large area away from the centre
    write_pgm(tmp_path / "c.pgm", img)
    m = load_ros_map(write_yaml(tmp_path / "c.yaml", "image: c.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n"))
    x, y = m.start
    assert 2 <= y < 10 and m.free[y, x]
    assert m.meta["start_source"] == "default"
    s = load_ros_map(write_yaml(tmp_path / "s.yaml",
                                "image: c.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nstart: [19, 19]\n"))
    assert s.start == (19, 19)


# ------------------------------------------------------------------------------------------
# error messages


def raises(match: str, fn, *args, **kw) -> str:
    with pytest.raises(MapError) as exc:
        fn(*args, **kw)
    msg = str(exc.value)
    assert match in msg, msg
    return msg


def test_bad_inputs(tmp_path):
    missing = tmp_path / "nope.png"
    assert "does not exist" in raises("nope.png", load_dungeon_png, missing)
    raises("nope.yaml", load_ros_map, tmp_path / "nope.yaml")
    txt = tmp_path / "text.png"
    txt.write_text("hello, not a picture")
    assert "not an image" in raises("text.png", load_dungeon_png, txt)
    assert "not valid YAML" in raises("bad.yaml", load_ros_map, write_yaml(tmp_path / "bad.yaml", "image: [unclosed\n"))
    assert "mapping" in raises("list.yaml", load_ros_map, write_yaml(tmp_path / "list.yaml", "- a\n- b\n"))
    msg = raises("keys.yaml", load_ros_map, write_yaml(tmp_path / "keys.yaml", "origin: [0, 0, 0]\n"))
    assert "image" in msg and "resolution" in msg
    msg = raises("ghost.pgm", load_ros_map, write_yaml(tmp_path / "ghost.yaml", "image: ghost.pgm\nresolution: 0.05\n"))
    assert "ghost.yaml" in msg
    write_pgm(tmp_path / "ok.pgm", np.full((16, 16), 254))
    for res in ("0", "-0.05"):
        raises("resolution", load_ros_map, write_yaml(tmp_path / "res.yaml", f"image: ok.pgm\nresolution: {res}\n"))
    raises("free_thresh", load_ros_map,
           write_yaml(tmp_path / "th.yaml", "image: ok.pgm\nresolution: 1\nfree_thresh: 0.9\noccupied_thresh: 0.1\n"))
    raises("mode", load_ros_map, write_yaml(tmp_path / "mo.yaml", "image: ok.pgm\nresolution: 1\nmode: fancy\n"))
    # no free cell
    write_pgm(tmp_path / "black.pgm", np.zeros((16, 16)))
    raises("no free cell", load_ros_map, write_yaml(tmp_path / "black.yaml", "image: black.pgm\nresolution: 1\n"))
    Image.fromarray(np.zeros((32, 32), np.uint8)).save(tmp_path / "black.png")
    raises("black.png", load_dungeon_png, tmp_path / "black.png", start=(1, 1))
    # no marker and no start
    p = tmp_path / "nomarker.png"
    write_dungeon_png(p, marker=None)
    msg = raises("nomarker.png", load_dungeon_png, p)
    assert "--start" in msg
    assert load_dungeon_png(p, start=(20, 20)).start == (20, 20)
    # start in a wall / outside: the message names the file
    assert "wall" in raises("nomarker.png", load_dungeon_png, p, start=(0, 0))
    assert "outside" in raises("nomarker.png", load_dungeon_png, p, start=(500, 5))
    raises("--start", load_dungeon_png, p, start=("a", 3))
    ry = write_yaml(tmp_path / "wall.yaml", "image: black.pgm\nresolution: 1\nstart: [3, 3]\n")
    write_pgm(tmp_path / "black.pgm", np.pad(np.full((16, 16), 254), 4))
    assert "wall" in raises("wall.yaml", load_ros_map, ry)
    # absurd sizes
    Image.fromarray(np.full((8, 8), 200, np.uint8)).save(tmp_path / "tiny.png")
    assert "at least" in raises("tiny.png", load_dungeon_png, tmp_path / "tiny.png", start=(1, 1))
    raises("wide.png", load_dungeon_png, png_header_only(tmp_path / "wide.png", 20001, 16))
    raises("huge.png", load_dungeon_png, png_header_only(tmp_path / "huge.png", 12000, 12000))
    write_yaml(tmp_path / "huge.yaml", "image: huge.png\nresolution: 1\n")
    raises("huge.png", load_ros_map, tmp_path / "huge.yaml")


def test_spec_errors(tmp_path):
    raises("accepted forms", load_map, tmp_path / "x.txt")
    raises("generated:SEED", load_map, "generated:abc")
    msg = raises("unknown knob", load_map, "generated:1:bogus=3")
    assert "loop_prob" in msg
    raises("directory", load_map, tmp_path)
    (tmp_path / "empty").mkdir()
    raises("empty", list_map_specs, tmp_path / "empty")
    raises("--num-maps", list_map_specs, "generated")
    raises("neither", list_map_specs, "nowhere/at/all")
    raises("range", list_map_specs, "generated:9-3")


# ------------------------------------------------------------------------------------------
# generator


def test_generator_properties():
    fractions = []
    t0 = time.perf_counter()
    maps = [generate_dungeon(s) for s in range(20)]
    per_map = (time.perf_counter() - t0) / 20
    assert per_map < 0.05
    for s, m in enumerate(maps):
        assert m.shape == (480, 640) and m.name == f"generated:{s}"
        assert ndimage.label(m.free)[1] == 1
        x, y = m.start
        assert m.free[y, x] and x % 16 == 8 and y % 16 == 8
        assert not m.free[:16].any() and not m.free[-16:].any()
        assert not m.free[:, :16].any() and not m.free[:, -16:].any()
        blocks = m.free.reshape(30, 16, 40, 16).sum(axis=(1, 3))
        assert np.isin(blocks, (0, 256)).all()
        fractions.append(m.free.mean())
    assert all(0.10 <= f <= 0.37 for f in fractions)
    assert 0.17 < np.mean(fractions) < 0.29  # real maps: 0.227 +- 0.037
    assert len({m.free.sum() for m in maps}) > 10


def test_generator_deterministic_and_knobs():
    a, b = generate_dungeon(123), generate_dungeon(123)
    assert np.array_equal(a.free, b.free) and a.start == b.start
    assert not np.array_equal(a.free, generate_dungeon(124).free)
    m = load_map("generated:123")
    assert np.array_equal(m.free, a.free) and m.name == "generated:123"
    k = load_map("generated:5:room_count=3-4,loop_prob=0,clutter=0,width=960,height=720")
    assert k.shape == (720, 960) and k.meta["knobs"]["room_count"] == (3, 4)
    assert k.name == "generated:5:room_count=3-4,loop_prob=0,clutter=0,width=960,height=720"
    assert ndimage.label(k.free)[1] == 1
    # no cycles and no pillars -> the occupied area is one component (the outside)
    assert ndimage.label(~k.free)[1] == 1
    s = load_map("generated:123", start=a.start)
    assert s.start == a.start
    with pytest.raises(MapError, match="wall"):
        load_map("generated:123", start=(0, 0))
    with pytest.raises(MapError, match="loop_prob"):
        generate_dungeon(1, loop_prob=2.0)


# ------------------------------------------------------------------------------------------
# spec lists


def test_list_map_specs(tmp_path):
    assert list_map_specs("generated", 3) == ["generated:0", "generated:1", "generated:2"]
    r = list_map_specs("generated:10000-10099")
    assert len(r) == 100 and r[0] == "generated:10000" and r[-1] == "generated:10099"
    assert list_map_specs("generated:10000-10099", 2) == ["generated:10000", "generated:10001"]
    assert list_map_specs("generated:4-5:clutter=0") == ["generated:4:clutter=0", "generated:5:clutter=0"]
    assert list_map_specs("generated:7") == ["generated:7"]
    for name in ["10.png", "2.png", "1.png", "b.yml", "a.yaml", "notes.txt", "map2.png", "map10.png", "ros.png"]:
        (tmp_path / name).write_text("x")
    (tmp_path / "ros.yaml").write_text("image: ros.png\nresolution: 1\n")
    names = [Path(p).name for p in list_map_specs(tmp_path)]
    assert names == ["1.png", "2.png", "10.png", "a.yaml", "b.yml", "map2.png", "map10.png", "ros.yaml"]
    assert [Path(p).name for p in list_map_specs(str(tmp_path), 2)] == ["1.png", "2.png"]
    assert "generated" in GENERATORS


def test_list_real_dir_natural_order():
    d = need_dungeon()
    names = [Path(p).name for p in list_map_specs(d, 11)]
    assert names == [f"{i}.png" for i in range(1, 12)]


def test_registered_generator_hook():
    def tiny(seed: int, size: int = 32) -> GridMap:
        free = np.zeros((size, size), bool)
        free[4:-4, 4:-4] = True
        return GridMap(free=free, start=(size // 2, size // 2), name=f"tiny:{seed}")

    GENERATORS["tiny"] = tiny
    try:
        assert load_map("tiny:3:size=40").shape == (40, 40)
        assert list_map_specs("tiny:1-2") == ["tiny:1", "tiny:2"]
    finally:
        del GENERATORS["tiny"]


# ------------------------------------------------------------ issue 35: maps read wrong
def _room_with_a_grey_half(path: Path, grey: int = 200) -> Path:
    """A 4 m x 3 m room at 0.05 m: wall border, the left half free (254), the right half light
    grey (p = 0.216: just above the default free_thresh 0.196, well below occupied_thresh)."""
    a = np.full((60, 80), 254, np.uint8)
    a[:, 40:] = grey
    a[:2, :] = a[-2:, :] = 0
    a[:, :2] = a[:, -2:] = 0
    return write_pgm(path, a)


@pytest.mark.parametrize("mode", ["scale", "trinary"])
def test_scale_mode_grid_reads_the_yaml_thresholds_as_trinary_does(tmp_path, mode):
    """In scale mode map_server gives the grey half 1..99 (between the YAML's thresholds); the
    engine's grid used to read those with its own defaults (5 <= 19: free), so `plan` said done
    where the same map in trinary mode (and load_ros_map) says the grey half is unknown."""
    from deepexplore.online import EngineConfig, ExplorationEngine, load_occupancy_grid, ros_to_belief
    from deepexplore.sensing.belief import UNKNOWN
    _room_with_a_grey_half(tmp_path / "m.pgm")
    y = write_yaml(tmp_path / "m.yaml", f"image: m.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nmode: {mode}\n")
    grid = load_occupancy_grid(y)
    belief = ros_to_belief(grid)
    assert (belief == UNKNOWN).sum() == load_ros_map(y).meta["unknown_cells"] == 56 * 38
    plan = ExplorationEngine(EngineConfig(planner="nearest", robot_radius=0.2)).update(grid, (1.0, 1.5))
    assert plan.status == "exploring", plan.summary()


def test_cli_plan_on_a_scale_map_explores(tmp_path, capsys):
    from deepexplore.cli import main as cli_main
    _room_with_a_grey_half(tmp_path / "m.pgm")
    y = write_yaml(tmp_path / "m.yaml", "image: m.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nmode: scale\n")
    assert cli_main(["plan", "--map", str(y), "--pose", "1.0,1.5", "--json"]) == 0
    assert '"status": "exploring"' in capsys.readouterr().out


@pytest.mark.parametrize("maxval, plain", [(1000, False), (65535, False), (100, False), (1000, True), (255, False)])
def test_pgm_of_any_maxval_is_scaled(tmp_path, maxval, plain):
    """A PGM's maxval (1000, 16-bit, 100) is full scale: walls (0) stay walls and free (maxval)
    stays free, in load_ros_map and in the engine's grid alike."""
    from deepexplore.online import load_occupancy_grid
    a = np.full((40, 60), maxval, np.int64)
    a[:3, :] = 0
    a[20, 10:30] = maxval // 2  # p = 0.5: unknown
    if plain:
        body = "\n".join(" ".join(map(str, row)) for row in a).encode()
        (tmp_path / "m.pgm").write_bytes(b"P2\n60 40\n%d\n" % maxval + body + b"\n")
    else:
        body = a.astype(">u2" if maxval > 255 else np.uint8).tobytes()
        (tmp_path / "m.pgm").write_bytes(b"P5\n60 40\n%d\n" % maxval + body)
    y = write_yaml(tmp_path / "m.yaml", "image: m.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n")
    gm = load_ros_map(y)
    assert gm.free.sum() == 37 * 60 - 20 and gm.meta["occupied_cells"] == 3 * 60 and gm.meta["unknown_cells"] == 20
    values = load_occupancy_grid(y).data[::-1]
    assert (values[:3] == 100).all() and (values[20, 10:30] == -1).all() and (values[3:20] == 0).all()


# ---------------------------------------------------------------------------- units
def test_a_ros_map_at_one_metre_cells_is_metric_and_gets_the_metric_profile(tmp_path):
    """A map's units come from what it is, not from its resolution: a ROS map at 1 m/cell is a
    metric map (the large profile plans on its 1 m cells), a Dungeon PNG is in pixels."""
    from deepexplore.config import LARGE, profile_for_map
    from deepexplore.sim.explorer import fit_to_profile

    free = np.zeros((40, 60), dtype=bool)
    free[2:38, 2:58] = True
    metres = GridMap(free, (10, 10), resolution=1.0, units="metres", name="one-metre")
    assert metres.metric and profile_for_map(metres.metric) == "large"
    back = load_map(save_ros_map(metres, tmp_path / "one_metre.yaml"))
    assert back.metric and back.units == "metres" and back.resolution == 1.0
    assert LARGE.for_map(back.resolution, back.metric).resolution == pytest.approx(1.0)
    assert fit_to_profile(back, LARGE) is back  # planned on its own cells, not refused as pixels
    # A map in pixels keeps its units through a YAML written by deepexplore (a "units" key).
    pixels = generate_dungeon(3)
    assert not pixels.metric and profile_for_map(pixels.metric) == "small"
    again = load_map(save_ros_map(pixels, tmp_path / "dungeon.yaml"))
    assert again.units == "pixels" and again == pixels
    with pytest.raises(MapError, match="in pixels"):
        fit_to_profile(pixels, LARGE)


def test_units_that_contradict_the_resolution_are_refused():
    from deepexplore.config import SMALL, SimConfig

    free = np.ones((8, 8), dtype=bool)
    with pytest.raises(MapError, match="resolution 1"):
        GridMap(free, (1, 1), resolution=0.05, units="pixels")
    with pytest.raises(MapError, match="units must be one of"):
        GridMap(free, (1, 1), units="feet")
    with pytest.raises(ValueError, match="units='metres'"):
        SMALL.with_(resolution=0.4)
    with pytest.raises(ValueError, match="units must be one of"):
        SimConfig(units="inches")
    assert GridMap(free, (1, 1), resolution=0.05).units == "metres" and GridMap(free, (1, 1)).units == "pixels"


def test_a_yaml_whose_units_key_is_not_metres_or_pixels_is_refused_with_the_fix(tmp_path):
    free = np.ones((20, 20), dtype=bool)
    path = save_ros_map(GridMap(free, (5, 5), resolution=0.05, name="m"), tmp_path / "m.yaml")
    for units, resolution in (("feet", 0.05), ("pixels", 0.05)):
        text = path.read_text().replace("resolution: 0.05", f"resolution: {resolution}")
        path.write_text(text.rstrip("\n") + f"\nunits: {units}\n")
        with pytest.raises(MapError, match="drop the units key for a map in metres"):
            load_map(path)
        path.write_text(text)
