"""Map specifications: one string names a map (file or generator seed) or a set of maps.

Command lines and configs pass strings, so every way to get a map goes through here:

- ``generated:SEED`` / ``generated:SEED:key=value,...`` — :func:`generate_dungeon` with knobs
- ``office:SEED[:knobs]`` / ``forest:SEED[:knobs]`` — the large-scale generators of
  :mod:`deepexplore.maps.office` and :mod:`deepexplore.maps.forest` (0.4 m cells; use them with
  the ``large`` profile)
- ``path/to/map.png`` — a Dungeon PNG; ``path/to/map.yaml`` (``.yml``) — a ROS map_server map

Sets (:func:`list_map_specs`): ``generated`` (needs n), ``generated:A-B`` (inclusive range),
a directory of maps. Further generators register in :data:`GENERATORS` under their prefix.

A generator spec follows the grammar of :mod:`deepexplore.specs` (the seed is its one plain
item, knobs are KEY=VALUE); knob values are read and checked by :mod:`deepexplore.maps.knobs`.
"""

from __future__ import annotations

import inspect
import os
import re
from pathlib import Path
from typing import Any, Callable

import yaml

from deepexplore.maps.forest import generate_forest
from deepexplore.maps.generator import generate_dungeon
from deepexplore.maps.gridmap import GridMap, MapError
from deepexplore.maps.knobs import parse_knob
from deepexplore.maps.loaders import DIRECTORY_HINT, load_dungeon_png, load_ros_map
from deepexplore.maps.office import generate_office
from deepexplore.specs import Spec, SpecError, parse_spec, spec_name

# Spec prefix -> generator. A generator is called as ``fn(seed, **knobs)`` and must return a
# GridMap that depends only on its arguments. Further generators register the same way:
#     GENERATORS["mine"] = generate_mine
GENERATORS: dict[str, Callable[..., GridMap]] = {
    "generated": generate_dungeon,
    "office": generate_office,   # office.py: 130 m x 100 m office floor, 0.4 m cells
    "forest": generate_forest,   # forest.py: 150 m x 150 m forest, 0.4 m cells
}

MAP_SUFFIXES = (".png", ".yaml", ".yml")
# Seeds are plain integers; a set's seed range has no signs (A-B, A <= B).
_SEED = re.compile(r"^[+-]?\d+$")
_SEED_RANGE = re.compile(r"^(\d+)-(\d+)$")


def _accepted_forms() -> str:
    gens = ", ".join(f"{p}:SEED[:key=value,...]" for p in GENERATORS)
    return f"{gens}, a .png Dungeon map, or a .yaml/.yml ROS map_server map"


def _parse(s: str) -> Spec:
    try:
        return parse_spec(s, what="map spec", form=_accepted_forms())
    except SpecError as exc:
        raise MapError(str(exc)) from None


def _knob_names(fn: Callable[..., GridMap]) -> tuple[list[str], bool]:
    """(keyword arguments after the seed, whether fn takes **kwargs)."""
    try:
        params = inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return [], True
    allowed = [n for n, p in list(params.items())[1:]
               if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]
    return allowed, any(p.kind == p.VAR_KEYWORD for p in params.values())


def _knobs(spec: Spec, fn: Callable[..., GridMap]) -> dict[str, Any]:
    """The KEY=VALUE items of a generator spec as fn's keyword arguments."""
    if len(spec.args) > 1:  # args[0] is the seed
        raise MapError(f"map spec {spec.text!r}: knob {spec.args[1]!r} is not key=value")
    if not spec.settings:
        return {}
    allowed, has_var_kw = _knob_names(fn)
    for key in spec.settings:
        if key not in allowed and not has_var_kw:
            raise MapError(
                f"map spec {spec.text!r}: unknown knob {key!r}; known knobs: {', '.join(allowed)}"
            )
    return {key: parse_knob(raw) for key, raw in spec.settings.items()}


def _generate(spec: Spec) -> GridMap:
    """The map of a generator spec ``prefix:SEED[:knobs]``."""
    s, prefix = spec.text, spec.name
    seed_text = spec.items[0].strip() if spec.items else ""
    if not _SEED.match(seed_text):
        raise MapError(
            f"map spec {s!r}: seed {seed_text!r} is not an integer; write {prefix}:SEED "
            f"(e.g. {prefix}:42) or {prefix}:SEED:key=value,..."
        )
    fn = GENERATORS[prefix]
    knobs = _knobs(spec, fn)
    try:
        m = fn(int(seed_text), **knobs)
    except MapError as exc:
        raise MapError(f"map spec {s!r}: {exc}") from None
    except (TypeError, ValueError) as exc:
        raise MapError(f"map spec {s!r}: bad knob value ({exc})") from None
    # A map with knobs is named by its whole spec, so results tell it from the default map.
    if ":".join(spec.items[1:]).strip():
        m = GridMap(free=m.free, start=m.start, resolution=m.resolution, origin=m.origin,
                    name=s, meta=m.meta, units=m.units)
    return m


def _with_start(m: GridMap, start: tuple[int, int] | None) -> GridMap:
    if start is None:
        return m
    return GridMap(free=m.free, start=start, resolution=m.resolution, origin=m.origin,
                   name=m.name, meta={**m.meta, "generated_start": m.start}, units=m.units)


def load_map(spec: str | os.PathLike, start: tuple[int, int] | None = None) -> GridMap:
    """Turn one map spec into a GridMap; ``start`` (x, y) overrides the map's own start."""
    s = os.fspath(spec)
    if isinstance(s, str) and ":" in s and spec_name(s) in GENERATORS:
        return _with_start(_generate(_parse(s)), start)

    path = Path(s)
    suffix = path.suffix.lower()
    if suffix == ".png":
        return load_dungeon_png(path, start)
    if suffix in (".yaml", ".yml"):
        return load_ros_map(path, start)
    if path.is_dir():
        raise MapError(f"map spec {s!r} is a directory, not a map; {DIRECTORY_HINT}. Accepted: {_accepted_forms()}")
    raise MapError(f"map spec {s!r} is not a map; accepted forms: {_accepted_forms()}")


def _natural_key(name: str) -> tuple:
    """1.png < 2.png < 10.png: digit runs compare as numbers (then the raw name breaks ties)."""
    parts = re.split(r"(\d+)", name)
    key = tuple((0, int(p), "") if p.isdigit() else (1, 0, p.lower()) for p in parts if p)
    return (key, name)


def _yaml_images(yaml_files: list[Path]) -> set[str]:
    """Images referenced by ROS YAMLs, so a directory's map.png is not listed twice."""
    used: set[str] = set()
    for f in yaml_files:
        try:
            data = yaml.safe_load(f.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, yaml.YAMLError):
            continue  # load_map reports the broken file when it is used
        if isinstance(data, dict) and isinstance(data.get("image"), str):
            img = Path(data["image"])
            if not img.is_absolute():
                img = f.parent / img
            used.add(os.path.normpath(str(img)))
    return used


def _generator_set(spec: Spec, n: int | None) -> list[str]:
    """``prefix``, ``prefix:SEED[:knobs]`` or ``prefix:A-B[:knobs]`` as single-map specs."""
    s, prefix = spec.text, spec.name
    if not ":".join(spec.items).strip():
        if n is None:
            raise MapError(
                f"map set {s!r} is unbounded; give a number of maps (e.g. --num-maps 100) "
                f"or a seed range {prefix}:A-B (e.g. {prefix}:10000-10099)"
            )
        return [f"{prefix}:{i}" for i in range(int(n))]
    seed_text = spec.items[0].strip()
    knob_text = ":".join(spec.items[1:])  # passed on verbatim: each map is named by its spec
    tail = f":{knob_text}" if knob_text else ""
    m = _SEED_RANGE.match(seed_text)
    if m:
        a, b = int(m.group(1)), int(m.group(2))
        if a > b:
            raise MapError(f"map set {s!r}: range {a}-{b} is empty; write {prefix}:LOW-HIGH")
        stop = b + 1 if n is None else min(b + 1, a + int(n))
        return [f"{prefix}:{i}{tail}" for i in range(a, stop)]
    if _SEED.match(seed_text):
        return [f"{prefix}:{seed_text}{tail}"]
    raise MapError(
        f"map set {s!r}: {seed_text!r} is not a seed or a range; write {prefix}, "
        f"{prefix}:SEED or {prefix}:A-B (e.g. {prefix}:10000-10099)"
    )


def _directory_set(path: Path, s: str, n: int | None) -> list[str]:
    """The map files of a directory in natural order, less PNGs that are a YAML's image."""
    files = [p for p in path.iterdir() if p.is_file() and p.suffix.lower() in MAP_SUFFIXES]
    used = _yaml_images([p for p in files if p.suffix.lower() in (".yaml", ".yml")])
    files = [p for p in files if os.path.normpath(str(p)) not in used]
    if not files:
        raise MapError(
            f"map directory {s!r} holds no .png/.yaml/.yml map; point --maps at a directory "
            f"of maps or use {', '.join(f'{p}:A-B' for p in GENERATORS)}"
        )
    files.sort(key=lambda p: _natural_key(p.name))
    if n is not None:
        files = files[: int(n)]
    return [str(p) for p in files]


def list_map_specs(maps: str | os.PathLike, n: int | None = None) -> list[str]:
    """Expand a map-set spec into individual map specs (first ``n`` when given).

    ``generated`` -> ``generated:0`` ... ``generated:n-1`` (n required);
    ``generated:A-B[:knobs]`` -> seeds A..B inclusive; ``generated:S[:knobs]`` -> that one;
    a directory -> its .png/.yaml/.yml files in natural order (PNGs used as the image of a YAML
    in the directory are left out); a single map file -> itself.
    """
    if n is not None and (isinstance(n, bool) or int(n) < 1):
        raise MapError(f"number of maps n={n!r} must be a positive integer (or None for all)")
    s = os.fspath(maps)
    if spec_name(s) in GENERATORS:
        return _generator_set(_parse(s), n)

    path = Path(s)
    if path.is_dir():
        return _directory_set(path, s, n)
    if path.is_file() and path.suffix.lower() in MAP_SUFFIXES:
        return [str(path)]
    raise MapError(
        f"map set {s!r} is neither a directory of maps nor a map spec; accepted: "
        f"{', '.join(GENERATORS)} (with n), {', '.join(f'{p}:A-B' for p in GENERATORS)}, "
        f"a directory, or one map ({_accepted_forms()})"
    )
