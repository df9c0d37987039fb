"""A saved ROS map_server map (YAML + PGM/PNG) as the OccupancyGrid that map_server publishes.

:func:`deepexplore.maps.loaders.load_ros_map` reads the same files as *ground truth* (free or
not); a robot's grid keeps unknown apart, so here every pixel becomes the int8 value that
ROS 1 map_server (``image_loader.cpp``) puts in ``/map``: with v the mean of the pixel's
channels (alpha included in trinary mode, as the loader does) and ``negate`` applied,
p = (255 - v) / 255 is 100 above ``occupied_thresh``, 0 below ``free_thresh``, and in between
-1 (trinary mode, or a transparent pixel) or 1 + 98 (p - free) / (occupied - free) (scale
mode); in raw mode v itself is the value (so 255 reads as -1). Rows are flipped to ROS order
(the image's bottom row is row 0). The YAML is checked by ``load_ros_map`` itself, so both
readers accept and refuse the same files.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from deepexplore.maps.loaders import _image_channels, _open_image, load_ros_map
from deepexplore.sensing.occupancy import OccupancyGrid


def ros_map_values(yaml_path: str | os.PathLike) -> tuple[np.ndarray, float, tuple[float, float, float]]:
    """(int8 values in ROS row order, resolution, origin (x, y, yaw)) of a map_server map."""
    gm = load_ros_map(yaml_path)  # validates the YAML and the image, names the fix on errors
    meta = gm.meta
    im = _open_image(Path(meta["image"]))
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
    return values[::-1].copy(), float(gm.resolution), (float(gm.origin[0]), float(gm.origin[1]), float(meta["yaw"]))


def load_occupancy_grid(yaml_path: str | os.PathLike) -> OccupancyGrid:
    """The :class:`OccupancyGrid` that map_server would publish for this YAML (thresholds of
    the grid: the YAML's, which on trinary values -1 / 0 / 100 decide nothing)."""
    values, resolution, origin = ros_map_values(yaml_path)
    return OccupancyGrid(values, resolution, origin)
