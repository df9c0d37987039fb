"""Ground-truth maps: the GridMap type, file loaders, the Dungeon generator and map specs."""

from deepexplore.maps.catalog import GENERATORS, list_map_specs, load_map
from deepexplore.maps.forest import generate_forest
from deepexplore.maps.generator import generate_dungeon
from deepexplore.maps.gridmap import GridMap, MapError
from deepexplore.maps.loaders import load_dungeon_png, load_ros_map, save_ros_map
from deepexplore.maps.office import generate_office

__all__ = [
    "GENERATORS",
    "GridMap",
    "MapError",
    "generate_dungeon",
    "generate_forest",
    "generate_office",
    "list_map_specs",
    "load_dungeon_png",
    "load_map",
    "load_ros_map",
    "save_ros_map",
]
