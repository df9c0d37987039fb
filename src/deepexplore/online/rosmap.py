"""A saved ROS map_server map (YAML + PGM/PNG) as the OccupancyGrid that map_server publishes.

:func:`deepexplore.maps.loaders.load_ros_map` reads the same files as *ground truth* (free or
not); a robot's grid keeps unknown apart, so here every pixel becomes the int8 value that
ROS 1 map_server (``image_loader.cpp``) puts in ``/map``: with v the mean of the pixel's
channels (alpha included in trinary mode, as the loader does) and ``negate`` applied,
p = (255 - v) / 255 is 100 above ``occupied_thresh``, 0 below ``free_thresh``, and in between
-1 (trinary mode, or a transparent pixel) or 1 + 98 (p - free) / (occupied - free) (scale
mode); in raw mode v itself is the value (so 255 reads as -1). Rows are flipped to ROS order
(the image's bottom row is row 0). The YAML is checked by ``load_ros_map``'s own checks
(:func:`~deepexplore.maps.loaders.read_ros_yaml`), so both readers refuse the same YAMLs; the
image too, except that a robot's map may be small (under ``MIN_SIDE`` pixels a side) or hold
no free cell, where the engine gives its own answer instead of a refusal.

The grid's own thresholds (:func:`grid_thresholds`) keep the YAML's meaning: in scale mode
the values 1..99 lie *between* the YAML's free and occupied thresholds, so the grid reads only
0 as free and only 100 as occupied (what ``load_ros_map`` and trinary mode call the same
pixels); raw values are read with the YAML's thresholds. PGMs of any maxval (1000, 16-bit)
come scaled to 0..255 from the image reader.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from deepexplore.maps.loaders import _image_channels, _open_image, read_ros_yaml
from deepexplore.sensing.occupancy import OccupancyGrid


def ros_map_values(yaml_path: str | os.PathLike) -> tuple[np.ndarray, float, tuple[float, float, float]]:
    """(int8 values in ROS row order, resolution, origin (x, y, yaw)) of a map_server map."""
    return _read(yaml_path)[:3]


def _read(yaml_path: str | os.PathLike) -> tuple[np.ndarray, float, tuple[float, float, float], dict]:
    """:func:`ros_map_values` and the YAML's settings (mode, thresholds; ``read_ros_yaml``'s).

    The YAML and the image get ``load_ros_map``'s checks, less two that are about ground truth:
    a robot's map may be smaller than MIN_SIDE (a map just begun) and may hold no free cell
    (nothing mapped yet, or a wrong ``negate``); the engine answers those (``stuck``)."""
    path = Path(yaml_path)
    meta = read_ros_yaml(path)  # validates the YAML, names the fix on errors
    im = _open_image(meta["image"], what=f"image of map YAML {str(path)!r},", min_side=1)
    chans, alpha = _image_channels(im)
    mode = meta["mode"]
    if alpha is not None and mode == "trinary":
        chans = np.concatenate([chans, alpha[..., None]], axis=-1)
    v = chans.mean(axis=-1)
    if meta["negate"]:
        v = 255.0 - v
    if mode == "raw":
        values = np.clip(np.floor(v), 0, 255).astype(np.uint8).view(np.int8)
    else:
        free_t, occ_t = meta["free_thresh"], meta["occupied_thresh"]
        p = (255.0 - v) / 255.0
        values = np.full(v.shape, -1, dtype=np.int8)
        if mode == "scale":
            mid = np.rint(1.0 + 98.0 * (p - free_t) / max(occ_t - free_t, 1e-12))
            between = (p >= free_t) & (p <= occ_t)
            if alpha is not None:
                between &= alpha >= 255.0
            values[between] = np.clip(mid[between], 1, 99).astype(np.int8)
        values[p > occ_t] = 100
        values[p < free_t] = 0
    origin = (float(meta["origin"][0]), float(meta["origin"][1]), float(meta["yaw"]))
    return values[::-1].copy(), float(meta["resolution"]), origin, meta


def grid_thresholds(meta: dict) -> dict[str, float]:
    """The OccupancyGrid thresholds that read a map's values as its YAML means them (``meta``:
    ``load_ros_map``'s): scale mode's 1..99 are unknown (0 free, 100 occupied), raw values meet
    the YAML's thresholds, and trinary values (-1 / 0 / 100) are the same under any."""
    if meta["mode"] == "scale":
        return {"free_thresh": 0.0, "occupied_thresh": 1.0}
    if meta["mode"] == "raw":
        free_t = min(float(meta["free_thresh"]), 0.99)
        return {"free_thresh": free_t, "occupied_thresh": max(float(meta["occupied_thresh"]), free_t + 0.01)}
    return {}


def load_occupancy_grid(yaml_path: str | os.PathLike) -> OccupancyGrid:
    """The :class:`OccupancyGrid` that map_server would publish for this YAML, with the
    thresholds (:func:`grid_thresholds`) that read it as the YAML says."""
    values, resolution, origin, meta = _read(yaml_path)
    return OccupancyGrid(values, resolution, origin, **grid_thresholds(meta))
