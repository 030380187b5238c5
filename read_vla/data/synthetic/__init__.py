"""A procedural driving world that renders schema rows: road layouts, traffic, an expert, a camera.

``make_scene(seed)`` returns one row of ``read_vla.data.schema`` (image as a PIL image),
deterministic from the seed; ``iter_scenes(seeds)`` generates many lazily.
"""

from .camera import CameraConfig, PinholeCamera
from .config import SyntheticConfig
from .roads import LAYOUTS
from .scene import iter_scenes, make_scene

__all__ = ["LAYOUTS", "CameraConfig", "PinholeCamera", "SyntheticConfig", "iter_scenes", "make_scene"]
