"""Which scenes a NAVSIM log yields, and the ego poses in them, as NAVSIM computes them.

Scene selection follows ``navsim/common/dataloader.py`` (``filter_scenes``) and
``navsim/common/dataclasses.py`` (``SceneFilter``) of autonomousvision/navsim: a log's
frames are cut into windows ``frames[i : i + num_frames]`` for ``i = 0, frame_interval,
2 * frame_interval, ...``; a window shorter than ``num_frames`` is dropped; with
``has_route`` a window whose current frame (index ``num_history_frames - 1``) has no
``roadblock_ids`` is dropped; the scene token is the current frame's token; a token list
keeps only the scenes it names. ``frame_interval=None`` means non-overlapping windows.

Poses follow ``Scene.from_scene_dict_list`` and ``convert_absolute_to_relative_se2_array``:
the global ego pose is ``(x, y, yaw)`` of ``ego2global_translation`` and the ``(w, x, y, z)``
quaternion ``ego2global_rotation``, with pyquaternion's ``yaw_pitch_roll[0]``
``atan2(2 (w z - x y), 1 - 2 (y^2 + z^2))`` (note ``- x y``, not the textbook ``+ x y``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from read_vla.conventions import NUM_POSES
from read_vla.geometry import from_frame, poses_to_frame, to_frame

from .pickles import NavsimDataError

# Keys of NAVSIM's SceneFilter YAML (navsim/planning/script/config/common/train_test_split/scene_filter).
_YAML_KEYS = {
    "num_history_frames",
    "num_future_frames",
    "frame_interval",
    "has_route",
    "max_scenes",
    "log_names",
    "tokens",
}
_IGNORED_YAML_KEYS = {
    "_target_",
    "_convert_",
    "include_synthetic_scenes",
    "synthetic_scene_tokens",
    "all_mapping",
    "reactive_synthetic_initial_tokens",
    "non_reactive_synthetic_initial_tokens",
    "synthetic_scenes_path",
}


@dataclass(frozen=True)
class SceneFilter:
    """NAVSIM's scene selection (``navsim.common.dataclasses.SceneFilter``)."""

    num_history_frames: int = 4  # frames up to and including the current one (2 Hz)
    num_future_frames: int = 8  # frames after the current one; >= 8 for the 4 s trajectory
    frame_interval: int | None = 1  # frames between window starts; None = non-overlapping windows
    has_route: bool = True  # drop scenes whose current frame has no route (roadblock_ids)
    max_scenes: int | None = None  # stop after this many scenes (None = all)
    log_names: tuple[str, ...] | None = None  # only these logs (None = every log of the split)
    tokens: frozenset[str] | None = field(default=None, repr=False)  # only these scene tokens

    def __post_init__(self) -> None:
        if self.tokens is not None and not isinstance(self.tokens, frozenset):
            object.__setattr__(self, "tokens", frozenset(self.tokens))  # O(1) membership per frame
        if self.log_names is not None and not isinstance(self.log_names, tuple):
            object.__setattr__(self, "log_names", tuple(self.log_names))
        if not isinstance(self.num_history_frames, int) or self.num_history_frames < 1:
            raise ValueError(f"num_history_frames must be an integer >= 1, got {self.num_history_frames!r}")
        if not isinstance(self.num_future_frames, int) or self.num_future_frames < NUM_POSES:
            raise ValueError(
                f"num_future_frames must be an integer >= {NUM_POSES} (the 4 s trajectory at 2 Hz), "
                f"got {self.num_future_frames!r}"
            )
        if self.frame_interval is not None and (
            not isinstance(self.frame_interval, int) or self.frame_interval < 1
        ):
            raise ValueError(f"frame_interval must be an integer >= 1 or None, got {self.frame_interval!r}")
        if self.max_scenes is not None and (not isinstance(self.max_scenes, int) or self.max_scenes < 1):
            raise ValueError(f"max_scenes must be a positive integer or None, got {self.max_scenes!r}")

    @property
    def num_frames(self) -> int:
        return self.num_history_frames + self.num_future_frames

    @property
    def step(self) -> int:
        """Frames between window starts (``num_frames`` when ``frame_interval`` is None)."""
        return self.num_frames if self.frame_interval is None else self.frame_interval

    def describe(self) -> dict:
        """JSON-friendly settings (the token list as its size)."""
        return {
            "num_history_frames": self.num_history_frames,
            "num_future_frames": self.num_future_frames,
            "frame_interval": self.frame_interval,
            "has_route": self.has_route,
            "max_scenes": self.max_scenes,
            "num_log_names": None if self.log_names is None else len(self.log_names),
            "num_tokens": None if self.tokens is None else len(self.tokens),
        }


def read_token_file(path) -> dict:
    """Scene tokens, and for NAVSIM's scene-filter YAML its other settings.

    Accepted: a NAVSIM ``SceneFilter`` YAML (``navtest.yaml``, ``navtrain.yaml``, ...; keys
    ``tokens``, ``log_names``, ``num_history_frames``, ``num_future_frames``,
    ``frame_interval``, ``has_route``, ``max_scenes``), a JSON list of tokens, or a text file
    with one token per line (blank lines and ``#`` comments ignored).

    Returns:
        A dict of :class:`SceneFilter` keyword arguments found in the file (``tokens`` always).

    Raises:
        NavsimDataError: for a missing file, bad YAML/JSON or an unexpected structure.
    """
    path = Path(path)
    if not path.is_file():
        raise NavsimDataError(path, "token file does not exist", kind="tokens")
    text = path.read_text(encoding="utf-8")
    if path.suffix.lower() in (".yaml", ".yml"):
        import yaml

        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as error:
            raise NavsimDataError(
                path, f"not valid YAML: {error}".replace("\n", " "), kind="tokens"
            ) from None
        if isinstance(data, list):
            data = {"tokens": data}
        if not isinstance(data, dict):
            raise NavsimDataError(
                path, "expected a NAVSIM scene-filter mapping or a list of tokens", kind="tokens"
            )
        unknown = sorted(set(data) - _YAML_KEYS - _IGNORED_YAML_KEYS)
        if unknown:
            raise NavsimDataError(
                path,
                f"unknown scene-filter key(s) {', '.join(unknown)}; expected {', '.join(sorted(_YAML_KEYS))}",
                kind="tokens",
            )
        settings = {key: data[key] for key in _YAML_KEYS if key in data}
    elif path.suffix.lower() == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as error:
            raise NavsimDataError(path, f"not valid JSON: {error}", kind="tokens") from None
        settings = {"tokens": data}
    else:
        lines = (line.split("#", 1)[0].strip() for line in text.splitlines())
        settings = {"tokens": [line for line in lines if line]}
    for key in ("tokens", "log_names"):
        values = settings.get(key)
        if values is None:
            continue
        if not isinstance(values, list) or not all(isinstance(v, str) and v for v in values):
            raise NavsimDataError(path, f"{key!r} must be a list of non-empty strings", kind="tokens")
    if settings.get("tokens") is not None:
        settings["tokens"] = frozenset(settings["tokens"])
    if settings.get("log_names") is not None:
        settings["log_names"] = tuple(settings["log_names"])
    return settings


def select_scenes(frames: list[dict], scene_filter: SceneFilter) -> list[int]:
    """Indices (into ``frames``) of the current frame of every scene ``scene_filter`` keeps.

    Args:
        frames: a log's frame dicts (``load_log``).
        scene_filter: the selection.

    Returns:
        Current-frame indices in log order; scene ``s`` spans
        ``frames[s - num_history_frames + 1 : s + num_future_frames + 1]``.
    """
    history = scene_filter.num_history_frames
    chosen = []
    for start in range(0, len(frames), scene_filter.step):
        if start + scene_filter.num_frames > len(frames):
            continue  # a window shorter than num_frames
        current = start + history - 1
        if scene_filter.has_route and len(frames[current].get("roadblock_ids") or ()) == 0:
            continue
        if scene_filter.tokens is not None and frames[current].get("token") not in scene_filter.tokens:
            continue
        chosen.append(current)
    return chosen


# ---------------------------------------------------------------------------- poses
def quaternion_yaw(quaternion) -> float:
    """NAVSIM's heading of a ``(w, x, y, z)`` quaternion: pyquaternion's ``yaw_pitch_roll[0]``."""
    w, x, y, z = (float(v) for v in quaternion)
    return float(np.arctan2(2.0 * (w * z - x * y), 1.0 - 2.0 * (y * y + z * z)))


def global_ego_pose(frame: dict) -> np.ndarray:
    """``(3,)`` global rear-axle pose ``(x, y, heading)`` of one frame."""
    translation = np.asarray(frame["ego2global_translation"], dtype=np.float64)
    return np.array([translation[0], translation[1], quaternion_yaw(frame["ego2global_rotation"])])


def to_ego_frame(origin: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Global ``(..., 3)`` poses relative to the global ``origin`` pose (NAVSIM's
    ``convert_absolute_to_relative_se2_array``), headings wrapped to (-pi, pi]."""
    return poses_to_frame(poses, origin)


def to_ego_points(origin: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Global ``(..., 2)`` points in the frame of the global pose ``origin``."""
    return to_frame(points, origin)


def to_global_points(origin: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Ego-frame ``(..., 2)`` points of the global pose ``origin`` in global coordinates."""
    return from_frame(points, origin)
