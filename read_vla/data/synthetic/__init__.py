"""A procedural driving world that renders schema rows: road layouts, traffic, an expert, a camera.

``make_scene(seed)`` returns one row of ``read_vla.data.schema`` (image as a PIL image),
deterministic from the seed; ``iter_scenes(seeds)`` generates many lazily.
``make_scene_group(seed)`` returns every row of the scene: one, or one per reachable branch
of an intersection for a counterfactual group (same image, ego state and traffic; another
command and expert; a shared ``group_id``).
"""

from .camera import CameraConfig, PinholeCamera
from .config import SyntheticConfig
from .roads import LAYOUTS
from .scene import iter_scene_groups, iter_scenes, make_scene, make_scene_group

__all__ = [
    "LAYOUTS",
    "CameraConfig",
    "PinholeCamera",
    "SyntheticConfig",
    "iter_scene_groups",
    "iter_scenes",
    "make_scene",
    "make_scene_group",
]
