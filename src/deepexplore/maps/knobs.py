"""Generator knobs: how a map generator's settings are written, read and checked.

A knob is a keyword argument of a generator in :data:`deepexplore.maps.catalog.GENERATORS`
(``generate_dungeon(7, room_count=(5, 7))``). A map spec writes knobs as ``key=value`` after
the seed, in the grammar of :mod:`deepexplore.specs`:
``generated:7:room_count=5-7,loop_prob=0.5``, ``office:3:area_scale=16``.

Reading (:func:`parse_knob`, the text of one value in a spec):

- ``5``, ``-3`` -> int; ``0.5``, ``.5``, ``1e-3`` -> float;
- ``A-B`` with non-negative numbers A and B -> the inclusive range ``(A, B)`` (``5-7``, ``0.2-0.4``);
- true/false, yes/no, on/off -> bool;
- anything else is kept as text, which the generator then refuses.

Checking (the validators below, called by the generators): each accepts the value as read
from a spec or given in Python (a number, or a (min, max) pair for a range) and returns it in
a canonical form (floats, or a tuple of two). A value that does not fit raises
:class:`~deepexplore.maps.gridmap.MapError` naming ``knob=value`` and the rule, e.g.
``generator knob loop_prob=2.0 must lie in [0, 1]``.
"""

from __future__ import annotations

import math
import re
from typing import Any

import numpy as np

from deepexplore.maps.gridmap import MapError
from deepexplore.specs import SpecError, parse_bool

_INT = re.compile(r"^[+-]?\d+$")
_FLOAT = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$")
_RANGE = re.compile(r"^(\d+\.?\d*|\.\d+)-(\d+\.?\d*|\.\d+)$")


def parse_knob(text: str) -> Any:
    """One knob value as written in a map spec: int, float, ``A-B`` range, bool, else the text."""
    t = text.strip()
    if _INT.match(t):
        return int(t)
    if _FLOAT.match(t):
        return float(t)
    m = _RANGE.match(t)
    if m:
        a, b = (parse_knob(g) for g in m.groups())
        return (a, b)
    try:  # after the numbers, so 1 and 0 stay ints
        return parse_bool(t)
    except SpecError:
        return t


def generator_seed(value: Any) -> int:
    """A generator seed: an int >= 0."""
    seed = int(value)
    if seed < 0:
        raise MapError(f"generator seed {seed} must be >= 0")
    return seed


def int_range(value: int | tuple[int, int] | list[int], name: str, lo: int = 0,
              hi: int | None = None) -> tuple[int, int]:
    """An int or an inclusive (min, max) int range, with ``lo <= min <= max`` (``<= hi`` if given)."""
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        a = b = int(value)
    else:
        try:
            a, b = (int(v) for v in value)  # type: ignore[union-attr]
        except (TypeError, ValueError):
            raise MapError(f"generator knob {name}={value!r} must be an int or a (min, max) pair") from None
    if a > b or a < lo or (hi is not None and b > hi):
        top = "" if hi is None else f" <= {hi}"
        raise MapError(f"generator knob {name}={value!r} must satisfy {lo} <= min <= max{top}")
    return a, b


def bounded_int(value: Any, name: str, lo: int, hi: int) -> int:
    """A whole number in ``[lo, hi]``: counts whose cost grows with them (redraw budgets)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise MapError(f"generator knob {name}={value!r} must be a whole number in [{lo}, {hi}]")
    if not lo <= int(value) <= hi:
        raise MapError(f"generator knob {name}={value!r} must lie in [{lo}, {hi}]")
    return int(value)


def fraction_range(value: float | tuple[float, float], name: str) -> tuple[float, float]:
    """A fraction or an inclusive (min, max) range of fractions, ``0 <= min <= max <= 1``."""
    try:
        if isinstance(value, (int, float)):
            a = b = float(value)
        else:
            a, b = (float(v) for v in value)
    except (TypeError, ValueError):
        raise MapError(f"generator knob {name}={value!r} must be a number or a (min, max) pair") from None
    if not (0.0 <= a <= b <= 1.0):
        raise MapError(f"generator knob {name}={value!r} must satisfy 0 <= min <= max <= 1")
    return a, b


def probability(value: float, name: str) -> float:
    """A probability in [0, 1]."""
    try:
        p = float(value)
    except (TypeError, ValueError):
        raise MapError(f"generator knob {name}={value!r} must be a probability") from None
    if not 0.0 <= p <= 1.0:
        raise MapError(f"generator knob {name}={value!r} must lie in [0, 1]")
    return p


def metre_range(value: Any, name: str, lo: float = 0.0) -> tuple[float, float]:
    """A length in metres or an inclusive (min, max) range of them, ``lo <= min <= max`` (finite)."""
    try:
        if isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool):
            a = b = float(value)
        else:
            a, b = (float(v) for v in value)
    except (TypeError, ValueError):
        raise MapError(
            f"generator knob {name}={value!r} must be a length in metres or a (min, max) pair"
        ) from None
    if not (lo <= a <= b) or not math.isfinite(b):
        raise MapError(f"generator knob {name}={value!r} must satisfy {lo} <= min <= max")
    return a, b


def non_negative(value: Any, name: str) -> float:
    """A finite number >= 0."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise MapError(f"generator knob {name}={value!r} must be a number") from None
    if not (v >= 0.0) or not math.isfinite(v):
        raise MapError(f"generator knob {name}={value!r} must be >= 0")
    return v


def bounded_number(value: Any, name: str, hi: float) -> float:
    """A number in ``[0, hi]``: densities, whose object counts (and run time) grow with them."""
    v = non_negative(value, name)
    if v > hi:
        raise MapError(f"generator knob {name}={value!r} must lie in [0, {hi:g}]")
    return v


# Generated maps at most this many cells, as metric ones (25 million: 5000 x 5000, 2 km x 2 km
# at 0.4 m): each cell costs several bytes in the belief, frontiers and graph of a run.
MAX_CELLS = 25_000_000


def pixel_grid(width: Any, height: Any) -> tuple[int, int]:
    """(width, height) in cells of a generated map: whole numbers >= 1, at most ``MAX_CELLS`` in all."""
    w, h = (bounded_int(v, n, 1, MAX_CELLS) for v, n in ((width, "width"), (height, "height")))
    if w * h > MAX_CELLS:
        raise MapError(f"generator: {w} x {h} cells is too many (at most {MAX_CELLS:,}); "
                       "use a smaller width and height")
    return w, h


def metric_grid(seed: Any, width_m: Any, height_m: Any, resolution: Any,
                min_side_m: float) -> tuple[int, int, int, float]:
    """(seed, width, height in cells, resolution) of a metric map, each checked.

    A side shorter than ``min_side_m`` metres or more than 25 million cells is refused.
    """
    seed = generator_seed(seed)
    res = non_negative(resolution, "resolution")
    if res <= 0:
        raise MapError(f"generator knob resolution={resolution!r} must be > 0 (metres per cell)")
    wm, hm = non_negative(width_m, "width_m"), non_negative(height_m, "height_m")
    if wm < min_side_m or hm < min_side_m:
        raise MapError(f"generator: a {wm} m x {hm} m map is too small; give at least {min_side_m} m a side")
    w, h = int(round(wm / res)), int(round(hm / res))
    if w * h > MAX_CELLS:
        raise MapError(f"generator: {w} x {h} cells is too many (at most {MAX_CELLS:,}); use a coarser "
                       "resolution or a smaller map")
    return seed, w, h, res


__all__ = ["MAX_CELLS", "bounded_int", "bounded_number", "fraction_range", "generator_seed", "int_range",
           "metre_range", "metric_grid", "non_negative", "parse_knob", "pixel_grid", "probability"]
