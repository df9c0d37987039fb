"""Reading and writing ground-truth maps: Dungeon PNGs and ROS map_server YAML + image.

Every failure is a :class:`MapError` whose message names the file and says how to fix it, so
a command-line user never sees a bare PIL or YAML traceback.
"""

from __future__ import annotations

import math
import os
import warnings
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml
from PIL import Image, UnidentifiedImageError
from scipy import ndimage

from deepexplore.maps.gridmap import GridMap, MapError

# Maps smaller than this cannot hold a robot and a sensor footprint; larger ones are almost
# certainly a wrong file (or a unit mistake) and would exhaust memory in the simulator.
MIN_SIDE = 16
MAX_SIDE = 20_000
MAX_CELLS = 100_000_000
# The coarsest cell a map_server map may have, in metres: the large profile's node spacing
# (2 m). Coarser cells put several graph nodes in one cell (a map at "resolution: 50", 50 mm
# written as metres, asked for 625 lattice nodes a cell and several GB) and leave the 20 m
# lidar a cell or two; checked from the YAML, before the image is read.
MAX_RESOLUTION = 2.0

# Dungeon PNGs: free = grey > 150, grey as skimage.io.imread(as_gray=True) * 255 truncated to
# int, which is what the paper's code computes.
DUNGEON_FREE_THRESHOLD = 150
_LUMA = np.array([0.2125, 0.7154, 0.0721])

# What save_ros_map writes and what map_server's tutorial maps use.
ROS_FREE_VALUE = 254
ROS_OCCUPIED_VALUE = 0
ROS_DEFAULTS: dict[str, Any] = {
    "origin": [0.0, 0.0, 0.0],
    "negate": 0,
    "occupied_thresh": 0.65,
    "free_thresh": 0.196,
    "mode": "trinary",
}
ROS_REQUIRED_KEYS = ("image", "resolution")
ROS_MODES = ("trinary", "scale", "raw")


# --------------------------------------------------------------------------------------------
# shared helpers


DIRECTORY_HINT = ("give one map file here; a directory of maps is a map set, for `deepexplore benchmark "
                  "--maps DIR` (or list_map_specs)")


def _check_file(path: Path, what: str) -> None:
    if path.is_dir():
        raise MapError(f"{what} {str(path)!r} is a directory, not a file; {DIRECTORY_HINT}")
    if not path.exists():
        raise MapError(f"{what} {str(path)!r} does not exist; check the path (relative paths are "
                       f"taken from {os.getcwd()!r})")
    if not path.is_file():
        raise MapError(f"{what} {str(path)!r} is not a file; give the path of a map file")


def _check_size(path: Path, width: int, height: int, min_side: int = MIN_SIDE) -> None:
    if width < min_side or height < min_side:
        raise MapError(
            f"map {str(path)!r} is {width} x {height} cells; maps must be at least "
            f"{min_side} cells on each side — is this the right file?"
        )
    if width > MAX_SIDE or height > MAX_SIDE or width * height > MAX_CELLS:
        raise MapError(
            f"map {str(path)!r} is {width} x {height} cells; at most {MAX_SIDE} cells a side and "
            f"{MAX_CELLS:,} cells in all are accepted — downsample the map (coarser resolution)"
        )


def _open_image(path: Path, what: str = "map image", min_side: int = MIN_SIDE) -> Image.Image:
    """Open and fully decode an image, checking its size before the pixels are decoded (at
    least ``min_side`` pixels a side, at most the MAX_SIDE and MAX_CELLS bounds)."""
    _check_file(path, what)
    try:
        with warnings.catch_warnings():
            # Our own size limit below replaces PIL's decompression-bomb warning.
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            im = Image.open(path)
            _check_size(path, *im.size, min_side)
            im.load()
    except MapError:
        raise
    except Image.DecompressionBombError as exc:
        raise MapError(
            f"{what} {str(path)!r} is too large ({exc}); at most {MAX_SIDE} cells a side and "
            f"{MAX_CELLS:,} cells in all are accepted — downsample the map"
        ) from None
    except UnidentifiedImageError:
        raise MapError(
            f"{what} {str(path)!r} is not an image PIL can read; give a PNG (or, from a ROS "
            "map YAML, a PGM/PNG) file"
        ) from None
    except (OSError, SyntaxError, ValueError) as exc:
        raise MapError(f"{what} {str(path)!r} cannot be decoded ({exc}); re-export the image") from None
    return im


def _image_channels(im: Image.Image) -> tuple[np.ndarray, np.ndarray | None]:
    """Pixel values as float 0..255: (H, W, C) colour/grey channels and the alpha or None.

    Palette, bilevel and 16-bit images are normalised here so that both loaders only ever see
    8-bit-scaled grey or RGB.
    """
    mode = im.mode
    if mode in ("1", "L"):
        return np.asarray(im.convert("L"), dtype=np.float64)[..., None], None
    if mode in ("I;16", "I;16L", "I;16B", "I;16N", "I"):
        a = np.asarray(im, dtype=np.float64)
        return (a / 257.0)[..., None], None  # 16-bit grey -> 0..255
    if mode == "F":
        a = np.asarray(im, dtype=np.float64)
        if a.size and np.nanmax(a) <= 1.0:
            a = a * 255.0
        return a[..., None], None
    if mode == "LA":
        a = np.asarray(im, dtype=np.float64)
        return a[..., :1], a[..., 1]
    if mode == "RGB":
        return np.asarray(im, dtype=np.float64), None
    has_alpha = mode in ("RGBA", "PA", "La", "RGBa") or "transparency" in im.info
    if has_alpha:
        a = np.asarray(im.convert("RGBA"), dtype=np.float64)
        return a[..., :3], a[..., 3]
    return np.asarray(im.convert("RGB"), dtype=np.float64), None


def _parse_start(start: Any, source: str) -> tuple[int, int]:
    try:
        x, y = start
        if isinstance(x, bool) or isinstance(y, bool):
            raise TypeError
        fx, fy = float(x), float(y)
        if not (fx.is_integer() and fy.is_integer()):
            raise ValueError
    except (TypeError, ValueError):
        raise MapError(
            f"start {start!r} from {source} is not a pair of integer cells; give it as X,Y "
            "(x = column, y = row, e.g. --start 120,64)"
        ) from None
    return int(fx), int(fy)


def _require_free(path: Path, free: np.ndarray) -> None:
    if not free.any():
        hint = ("negate and free_thresh in the YAML" if path.suffix.lower() in (".yaml", ".yml")
                else "Dungeon PNGs need free cells with grey > 150")
        raise MapError(f"map {str(path)!r} has no free cell; check the free/occupied encoding ({hint})")


def _make_gridmap(path: Path, free: np.ndarray, start: tuple[int, int], **kw: Any) -> GridMap:
    """Build the GridMap named after the file so that start errors name the file too."""
    _require_free(path, free)
    try:
        return GridMap(free=free, start=start, name=str(path), **kw)
    except MapError as exc:
        raise MapError(f"{exc} (pass another --start X,Y)") from None


def default_start(free: np.ndarray) -> tuple[int, int]:
    """A deterministic start for maps that do not carry one.

    The free cell nearest to the map centre that lies in the largest 4-connected free
    component: the centre is where a human would put the robot, and restricting to the largest
    component keeps it out of small sealed-off pockets (closets, noise specks) from which
    nothing can be explored. Ties go to the first cell in row-major order.
    """
    labels, n = ndimage.label(free)
    if n == 0:
        raise MapError("map has no free cell")
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    biggest = int(np.argmax(sizes))
    ys, xs = np.nonzero(labels == biggest)
    h, w = free.shape
    d2 = (xs - (w - 1) / 2.0) ** 2 + (ys - (h - 1) / 2.0) ** 2
    i = int(np.argmin(d2))
    return int(xs[i]), int(ys[i])


# --------------------------------------------------------------------------------------------
# Dungeon PNG


def _composite_on_white(im: Image.Image) -> np.ndarray:
    """Channels as float 0..1, (H, W, C), with any alpha composited on white (skimage's
    ``rgba2rgb``); uint8 -> float as ``img_as_float`` does it (multiply by 1/255)."""
    chans, alpha = _image_channels(im)
    c = np.multiply(chans, 1.0 / 255.0)
    if alpha is not None and not (alpha == 255.0).all():  # opaque: compositing is the identity
        a = np.multiply(alpha, 1.0 / 255.0)[..., None]
        c = np.clip((1.0 - a) * 1.0 + a * c, 0.0, 1.0)
    return c


def dungeon_grey(im: Image.Image) -> np.ndarray:
    """Integer grey 0..255 as the paper's code gets it.

    ``(skimage.io.imread(path, as_gray=True) * 255).astype(int)``: alpha composited on white,
    luminance weights 0.2125/0.7154/0.0721, truncation to int — so that our free masks (and
    free-cell counts) are those behind the published numbers. Single-channel images without
    alpha keep their own grey values (skimage leaves them unconverted).
    """
    return _dungeon_grey(im, _composite_on_white(im))


def _dungeon_grey(im: Image.Image, c: np.ndarray) -> np.ndarray:
    if c.shape[-1] == 1:
        if im.mode in ("1", "L"):
            return np.asarray(im.convert("L"), dtype=np.int64)
        return np.floor(c[..., 0] * 255.0 + 1e-9).astype(np.int64)
    return (c @ _LUMA * 255.0).astype(np.int64)


def _find_marker(c: np.ndarray) -> np.ndarray | None:
    """Mask of the yellow start square (the real files use RGB 255, 216, 0)."""
    if c.shape[-1] != 3:
        return None
    rgb = c * 255.0
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    mask = (r > 180) & (g > 150) & (b < 100) & (r - b > 120)
    if not mask.any():
        return None
    labels, n = ndimage.label(mask)
    if n > 1:  # several yellow blobs: the square is the biggest, the rest is noise
        sizes = np.bincount(labels.ravel())
        sizes[0] = 0
        mask = labels == int(np.argmax(sizes))
    return mask


def load_dungeon_png(
    path: str | os.PathLike,
    start: tuple[int, int] | None = None,
    *,
    marker_rule: Literal["centre", "paper"] = "centre",
) -> GridMap:
    """Load a Dungeon map (free = grey > 150, yellow square = start).

    ``start`` (x, y) overrides the marker, so maps without one (or hand-drawn ones) still load.
    ``marker_rule="centre"`` starts at the centre of the square (rounded, 16x16 -> offset 8,8);
    ``"paper"`` reproduces the paper code's rule — the 128th marker pixel in row-major order,
    i.e. offset (15, 7) in the square — for comparisons with numbers from the authors'
    simulator (the files in shared/reference use it). Both are stored in ``meta``.
    """
    path = Path(path)
    im = _open_image(path)
    c = _composite_on_white(im)
    free = _dungeon_grey(im, c) > DUNGEON_FREE_THRESHOLD
    _require_free(path, free)
    meta: dict[str, Any] = {"source": "dungeon_png", "path": str(path)}

    mask = _find_marker(c)
    marker_start: tuple[int, int] | None = None
    if mask is not None:
        ys, xs = np.nonzero(mask)
        x0, x1, y0, y1 = int(xs.min()), int(xs.max()), int(ys.min()), int(ys.max())
        cx = math.floor((x0 + x1) / 2.0 + 0.5)
        cy = math.floor((y0 + y1) / 2.0 + 0.5)
        cand = mask & free
        if cand.any():
            if cand[cy, cx]:
                marker_start = (cx, cy)
            else:  # odd-shaped or partly dark marker: nearest free marker pixel to the centre
                cys, cxs = np.nonzero(cand)
                i = int(np.argmin((cxs - cx) ** 2 + (cys - cy) ** 2))
                marker_start = (int(cxs[i]), int(cys[i]))
            pys, pxs = np.nonzero(cand)  # row-major order, as np.nonzero returns it
            k = min(127, len(pxs) - 1)
            meta["paper_start"] = (int(pxs[k]), int(pys[k]))
        meta["marker_bbox"] = (x0, y0, x1, y1)
    meta["marker_start"] = marker_start

    if start is not None:
        chosen = _parse_start(start, "the start argument")
    elif marker_start is not None:
        if marker_rule == "paper":
            chosen = meta["paper_start"]
        elif marker_rule == "centre":
            chosen = marker_start
        else:
            raise MapError(f"marker_rule {marker_rule!r} is not 'centre' or 'paper'")
    elif mask is not None:
        raise MapError(
            f"map {str(path)!r}: the yellow start marker covers no free cell; "
            "pass the start explicitly with --start X,Y (x = column, y = row)"
        )
    else:
        raise MapError(
            f"map {str(path)!r} has no yellow start marker (16 x 16, RGB about 255,216,0); "
            "pass the start explicitly with --start X,Y (x = column, y = row, in pixels)"
        )
    return _make_gridmap(path, free, chosen, resolution=1.0, origin=(0.0, 0.0), meta=meta, units="pixels")


# --------------------------------------------------------------------------------------------
# ROS map_server


def _read_yaml(path: Path) -> dict:
    _check_file(path, "map YAML")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise MapError(f"map YAML {str(path)!r} is not a text file; give a ROS map_server YAML") from None
    except OSError as exc:
        raise MapError(f"map YAML {str(path)!r} cannot be read ({exc})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
        problem = getattr(exc, "problem", None) or next(iter(str(exc).splitlines()), type(exc).__name__)
        raise MapError(
            f"map YAML {str(path)!r} is not valid YAML ({where}{problem}); fix the syntax"
        ) from None
    if not isinstance(data, dict):
        raise MapError(
            f"map YAML {str(path)!r} is not a mapping of keys; a ROS map YAML needs at least "
            f"{', '.join(ROS_REQUIRED_KEYS)} (see the map_server documentation)"
        )
    missing = [k for k in ROS_REQUIRED_KEYS if k not in data]
    if missing:
        raise MapError(
            f"map YAML {str(path)!r} lacks the required key(s) {', '.join(missing)}; add them "
            "(image: file name relative to the YAML, resolution: metres per cell)"
        )
    return data


def _yaml_float(data: dict, key: str, path: Path) -> float:
    v = data[key]
    try:
        if isinstance(v, bool):
            raise TypeError
        f = float(v)
    except (TypeError, ValueError):
        raise MapError(f"map YAML {str(path)!r}: {key} = {v!r} is not a number") from None
    if not math.isfinite(f):
        raise MapError(f"map YAML {str(path)!r}: {key} = {v!r} is not finite")
    return f


def _yaml_resolution(cfg: dict, path: Path) -> float:
    """The YAML's resolution: metres per cell, > 0 and at most ``MAX_RESOLUTION``."""
    resolution = _yaml_float(cfg, "resolution", path)
    if resolution <= 0:
        raise MapError(
            f"map YAML {str(path)!r}: resolution = {resolution} must be > 0 (metres per cell)"
        )
    if resolution > MAX_RESOLUTION:
        mm = f"; {resolution:g} mm would be {resolution / 1000:g}" if resolution >= 10 else ""
        raise MapError(
            f"map YAML {str(path)!r}: resolution = {resolution:g} metres per cell is coarser than MAX_RESOLUTION "
            f"= {MAX_RESOLUTION:g} m (the large profile's node spacing){mm}: map_server resolutions are metres "
            "per cell (0.05 is 5 cm); fix the resolution key"
        )
    return resolution


def read_ros_yaml(path: Path) -> dict[str, Any]:
    """A map_server YAML's settings, every one checked (the message names the key and the fix):
    ``data`` (the YAML as read), ``resolution``, ``origin`` (x, y), ``yaw``, ``occupied_thresh``,
    ``free_thresh``, ``negate``, ``mode`` and ``image`` (the image's path, which exists). Shared
    by :func:`load_ros_map` and the robot-map reader (:mod:`deepexplore.online.rosmap`)."""
    data = _read_yaml(path)
    cfg = {**ROS_DEFAULTS, **{k: v for k, v in data.items() if v is not None}}

    resolution = _yaml_resolution(cfg, path)
    origin_raw = cfg["origin"]
    if not isinstance(origin_raw, (list, tuple)) or len(origin_raw) not in (2, 3):
        raise MapError(f"map YAML {str(path)!r}: origin = {origin_raw!r} must be [x, y, yaw]")
    origin_vals = [_yaml_float({"origin": o}, "origin", path) for o in origin_raw]
    yaw = origin_vals[2] if len(origin_vals) == 3 else 0.0
    occ_th = _yaml_float(cfg, "occupied_thresh", path)
    free_th = _yaml_float(cfg, "free_thresh", path)
    if not (0.0 <= free_th <= occ_th <= 1.0):
        raise MapError(
            f"map YAML {str(path)!r}: need 0 <= free_thresh ({free_th}) <= occupied_thresh "
            f"({occ_th}) <= 1"
        )
    negate_raw = cfg["negate"]
    if negate_raw in (0, 1, True, False):
        negate = bool(negate_raw)
    else:
        raise MapError(f"map YAML {str(path)!r}: negate = {negate_raw!r} must be 0 or 1")
    mode = str(cfg["mode"]).lower()
    if mode not in ROS_MODES:
        raise MapError(
            f"map YAML {str(path)!r}: mode = {cfg['mode']!r} must be one of {', '.join(ROS_MODES)}"
        )
    image_name = cfg["image"]
    if not isinstance(image_name, str) or not image_name:
        raise MapError(f"map YAML {str(path)!r}: image = {image_name!r} must be a file name")
    image_path = Path(image_name)
    if not image_path.is_absolute():
        image_path = path.parent / image_path
    if image_path.is_dir():
        raise MapError(f"map YAML {str(path)!r} refers to image {str(image_path)!r}, which is a directory; "
                       "set the image key to the map's image file (a path relative to the YAML)")
    if not image_path.is_file():
        raise MapError(
            f"map YAML {str(path)!r} refers to image {str(image_path)!r}, which does not exist; "
            "put the image next to the YAML or fix the image key"
        )
    return {"data": data, "resolution": resolution, "origin": (origin_vals[0], origin_vals[1]), "yaw": yaw,
            "occupied_thresh": occ_th, "free_thresh": free_th, "negate": negate, "mode": mode, "image": image_path}


def load_ros_map(yaml_path: str | os.PathLike, start: tuple[int, int] | None = None) -> GridMap:
    """Load a ROS map_server map (YAML + PGM/PNG) as ground truth.

    Occupancy follows map_server: with v the mean of the pixel's channels (map_server averages
    alpha in too in trinary mode, and so do we), p = (255 - v) / 255, or v / 255 when
    ``negate``; free if p < free_thresh, occupied if p > occupied_thresh, unknown otherwise.
    Ground truth has no "unknown", so unknown (and, in scale mode, intermediate) cells count as
    occupied: the robot must not plan through what the map maker did not know was free. In raw
    mode v itself is the occupancy in percent and free means v < 100 * free_thresh.

    The array stays in image orientation (row 0 = top row of the image); ``origin`` is the
    world position of the lower-left cell, as in the YAML. Optional keys (negate 0,
    occupied_thresh 0.65, free_thresh 0.196, origin [0, 0, 0], mode trinary) get map_server's
    tutorial defaults when absent.

    Start: the ``start`` argument, else a ``start: [x, y]`` key in the YAML (cells, x = column,
    y = row from the top), else :func:`default_start` (nearest free cell to the map centre in
    the largest connected free component).
    """
    path = Path(yaml_path)
    settings = read_ros_yaml(path)
    data, resolution, yaw = settings["data"], settings["resolution"], settings["yaw"]
    occ_th, free_th, negate, mode = (settings[k] for k in ("occupied_thresh", "free_thresh", "negate", "mode"))
    image_path, origin_vals = settings["image"], settings["origin"]
    im = _open_image(image_path, what=f"image of map YAML {str(path)!r},")

    chans, alpha = _image_channels(im)
    if alpha is not None and mode == "trinary":
        chans = np.concatenate([chans, alpha[..., None]], axis=-1)
    v = chans.mean(axis=-1)
    if negate:
        v = 255.0 - v
    if mode == "raw":
        free = v < 100.0 * free_th
        unknown = v > 100.0
        occupied = ~free & ~unknown
    else:
        p = (255.0 - v) / 255.0
        free = p < free_th
        occupied = p > occ_th
        unknown = ~free & ~occupied

    if start is not None:
        chosen = _parse_start(start, "the start argument")
        start_source = "argument"
    elif data.get("start") is not None:
        chosen = _parse_start(data["start"], f"the start key of {str(path)!r}")
        start_source = "yaml"
    else:
        _require_free(path, free)
        chosen = default_start(free)
        start_source = "default"

    meta = {
        "source": "ros_map",
        "path": str(path),
        "image": str(image_path),
        "negate": negate,
        "occupied_thresh": occ_th,
        "free_thresh": free_th,
        "mode": mode,
        "yaw": yaw,
        "unknown_cells": int(unknown.sum()),
        "occupied_cells": int(occupied.sum()),
        "start_source": start_source,
    }
    # A ROS map's cells have a size, 1 m included; only a map deepexplore wrote from a map
    # in pixels says otherwise (``units: pixels``, see save_ros_map).
    units = data.get("units", "metres")
    if units not in ("metres", "pixels") or (units == "pixels" and resolution != 1.0):
        raise MapError(f"map YAML {str(path)!r}: units {units!r} must be metres, or pixels with resolution 1; "
                       "drop the units key for a map in metres")
    return _make_gridmap(
        path, free, chosen, resolution=resolution,
        origin=(origin_vals[0], origin_vals[1]), meta=meta, units=units,
    )


def save_ros_map(gridmap: GridMap, yaml_path: str | os.PathLike) -> Path:
    """Write a map as map_server YAML + binary PGM (free 254, occupied 0) beside it.

    The start goes into the YAML's ``start`` key so that :func:`load_ros_map` gets the same
    map back (free array, start, resolution, origin) and episodes are reproducible. Returns the
    YAML path.
    """
    yaml_path = Path(yaml_path)
    pgm_path = yaml_path.with_suffix(".pgm")
    if pgm_path == yaml_path:
        raise MapError(f"map YAML path {str(yaml_path)!r} must not end in .pgm; use .yaml")
    free = np.asarray(gridmap.free, dtype=bool)
    h, w = free.shape
    pix = np.where(free, ROS_FREE_VALUE, ROS_OCCUPIED_VALUE).astype(np.uint8)
    doc = {
        "image": pgm_path.name,
        "resolution": float(gridmap.resolution),
        "origin": [float(gridmap.origin[0]), float(gridmap.origin[1]),
                   float(gridmap.meta.get("yaw", 0.0)) if isinstance(gridmap.meta, dict) else 0.0],
        "negate": 0,
        "occupied_thresh": ROS_DEFAULTS["occupied_thresh"],
        "free_thresh": ROS_DEFAULTS["free_thresh"],
        "mode": "trinary",
        "start": [int(gridmap.start[0]), int(gridmap.start[1])],
    }
    if not gridmap.metric:  # so that it loads back in pixels, not as 1 m cells
        doc["units"] = "pixels"
    try:
        with open(pgm_path, "wb") as f:
            f.write(b"P5\n%d %d\n255\n" % (w, h))
            f.write(pix.tobytes())
        header = f"# {gridmap.name or 'map'} — written by deepexplore; start is [x, y] in cells\n"
        yaml_path.write_text(header + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None), encoding="utf-8")
    except OSError as exc:
        raise MapError(f"cannot write map {str(yaml_path)!r} ({exc}); check the directory") from None
    return yaml_path
