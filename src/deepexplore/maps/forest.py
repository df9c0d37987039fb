"""Seeded outdoor forests on a metric grid: ``forest:SEED[:knobs]``.

A stand-in for the paper's §V-B Gazebo forest (150 m x 150 m) on the 0.4 m grid of the
``large`` profile. Sizes and knobs are in metres and converted with ``resolution``; the map is
in cells like every GridMap. Deterministic per (seed, knobs), numpy and scipy only; the free
space is one area containing the start (:mod:`deepexplore.maps.metric`).

Knobs: ``forest:3:tree_density=8,patchiness=0`` (how knobs are written and checked:
:mod:`deepexplore.maps.knobs`).
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

from deepexplore.maps.gridmap import GridMap
from deepexplore.maps.knobs import bounded_number, metre_range, metric_grid, non_negative, probability
from deepexplore.maps.metric import keep_component, stable_lattice

# Bound on the knobs whose cost grows without limit: a forest places one Python-level disc per
# tree and bush (100 per 100 m^2 is one per square metre, a thicket; the defaults are 4 and 1).
MAX_DENSITY = 100.0


def _disc(free: np.ndarray, cx: float, cy: float, r: float) -> None:
    """Occupy the cells whose centres lie within r of (cx, cy), and the cell holding it."""
    h, w = free.shape
    x0, x1 = max(0, int(math.floor(cx - r))), min(w - 1, int(math.floor(cx + r)))
    y0, y1 = max(0, int(math.floor(cy - r))), min(h - 1, int(math.floor(cy + r)))
    if x0 > x1 or y0 > y1:
        return
    dx = np.arange(x0, x1 + 1) + 0.5 - cx
    dy = np.arange(y0, y1 + 1)[:, None] + 0.5 - cy
    inside = dx * dx + dy * dy <= r * r
    free[y0:y1 + 1, x0:x1 + 1] &= ~inside
    ix, iy = int(cx), int(cy)
    if 0 <= ix < w and 0 <= iy < h:
        free[iy, ix] = False


def _density_field(rng: np.random.Generator, h: int, w: int, cell: int) -> np.ndarray:
    """A smooth random field in [0, 1] with features about ``cell`` cells across."""
    gh, gw = h // cell + 3, w // cell + 3
    coarse = ndimage.gaussian_filter(rng.standard_normal((gh, gw)), 1.0, mode="wrap")
    # Ranks make the field uniform on [0, 1]; squaring leaves clearings where it is low.
    ranks = np.argsort(np.argsort(coarse.ravel())).reshape(coarse.shape) / max(1, coarse.size - 1)
    fine = ndimage.zoom(ranks ** 2, (h / (gh - 2), w / (gw - 2)), order=1)
    return np.clip(fine[:h, :w], 0.0, 1.0)


def _scatter(rng, n: int, field: np.ndarray, patchiness: float) -> np.ndarray:
    """About n points (x, y), uniform when patchiness = 0, following the field when 1."""
    h, w = field.shape
    accept_mean = (1 - patchiness) + patchiness * float(field.mean())
    m = int(math.ceil(n / max(accept_mean, 1e-3) * 1.1)) + 8
    pts = rng.random((m, 2)) * np.array([w, h])
    f = field[pts[:, 1].astype(int).clip(0, h - 1), pts[:, 0].astype(int).clip(0, w - 1)]
    keep = rng.random(m) < (1 - patchiness) + patchiness * f
    return pts[keep][:n]


def generate_forest(
    seed: int,
    width_m: float = 150.0,
    height_m: float = 150.0,
    resolution: float = 0.4,
    *,
    tree_density: float = 4.0,
    trunk_diameter: float | tuple[float, float] = (0.3, 1.0),
    bush_density: float = 1.0,
    bush_size: float | tuple[float, float] = (1.0, 3.0),
    patchiness: float = 0.6,
    patch_size: float = 25.0,
    start_clearance: float = 1.5,
    start_lattice: float = 2.0,
) -> GridMap:
    """An outdoor forest of ``width_m`` x ``height_m`` metres on a ``resolution`` m grid.

    Open ground inside a boundary wall, with trunks (discs ``trunk_diameter`` m across,
    ``tree_density`` per 100 m^2) and bushes (blobs of 3-5 overlapping discs, ``bush_size``
    m across, ``bush_density`` per 100 m^2; each density at most ``MAX_DENSITY``).
    ``patchiness`` in [0, 1] makes the density follow a smooth random field with features
    about ``patch_size`` m across (dense stands and clearings; 0 = uniform). Pockets cut off
    by the vegetation are filled, so the free space is one area; the start is a random cell
    at least ``start_clearance`` m from any obstacle, on a node of a ``start_lattice`` m node
    lattice (the ``large`` profile's 2 m, under either rounding of it; 0 = anywhere) when such
    a cell exists.
    """
    seed, w, h, res = metric_grid(seed, width_m, height_m, resolution, 10.0)
    td = bounded_number(tree_density, "tree_density", MAX_DENSITY)
    bd = bounded_number(bush_density, "bush_density", MAX_DENSITY)
    tdm = metre_range(trunk_diameter, "trunk_diameter", lo=0.0)
    bsm = metre_range(bush_size, "bush_size", lo=0.0)
    patch = probability(patchiness, "patchiness")
    psize = non_negative(patch_size, "patch_size")
    clear_m = non_negative(start_clearance, "start_clearance")
    lattice = non_negative(start_lattice, "start_lattice") / res
    rng = np.random.default_rng(seed)

    area = (w * res) * (h * res)
    free = np.ones((h, w), dtype=bool)
    free[0, :] = free[-1, :] = False
    free[:, 0] = free[:, -1] = False
    field = _density_field(rng, h, w, max(4, int(round(psize / res))))
    n_trees = int(rng.poisson(td * area / 100.0))
    n_bushes = int(rng.poisson(bd * area / 100.0))
    trees = _scatter(rng, n_trees, field, patch)
    for x, y in trees:
        _disc(free, x, y, rng.uniform(*tdm) / res / 2)
    bushes = _scatter(rng, n_bushes, field, patch)
    for x, y in bushes:
        size = rng.uniform(*bsm) / res
        for _ in range(int(rng.integers(3, 6))):
            r = size / 2 * rng.uniform(0.45, 0.7)
            ox, oy = rng.uniform(-1, 1, 2) * (size / 2 - r)
            _disc(free, x + ox, y + oy, r)

    dist = ndimage.distance_transform_edt(free)
    need = max(1.0, clear_m / res)
    ok = dist >= need
    on_lattice = ok & stable_lattice(h, lattice)[:, None] & stable_lattice(w, lattice)[None, :]
    cand = np.argwhere(on_lattice if on_lattice.any() else ok)
    if not len(cand):
        cand = np.argwhere(dist == dist.max())
    y, x = (int(v) for v in cand[int(rng.integers(len(cand)))])
    start = (x, y)
    free, filled = keep_component(free, start)
    meta = {
        "source": "generator",
        "generator": "forest",
        "seed": seed,
        "trees": int(len(trees)),
        "bushes": int(len(bushes)),
        "filled_cells": filled,
        "knobs": {
            "width_m": float(width_m), "height_m": float(height_m), "resolution": res,
            "tree_density": td, "trunk_diameter": tdm, "bush_density": bd, "bush_size": bsm,
            "patchiness": patch, "patch_size": psize, "start_clearance": clear_m,
            "start_lattice": lattice * res,
        },
    }
    return GridMap(free=free, start=start, resolution=res, origin=(0.0, 0.0),
                   name=f"forest:{seed}", meta=meta, units="metres")
