"""Configuration of the synthetic driving world: layouts, traffic, camera and commands."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

from read_vla.field.grid import FieldGrid

from .camera import CameraConfig
from .topdown import PIXELS_PER_METRE_RANGE

IMAGE_KINDS = ("camera", "bev")  # what SyntheticConfig.image may draw


@dataclass(frozen=True)
class SyntheticConfig:
    """What :func:`~read_vla.data.synthetic.make_scene` samples from. Every range is ``(low, high)``."""

    camera: CameraConfig = field(default_factory=CameraConfig)  # front camera intrinsics and mounting
    grid: FieldGrid = field(default_factory=FieldGrid)  # BEV grid of the non_drivable raster
    supersample: int = 2  # render at this many times the resolution, then average (anti-aliasing)
    # "camera": the front camera's view; "bev": a top-down raster of the field grid that draws
    # the drivable area, the agents' current boxes and the ego (read_vla.data.synthetic.topdown),
    # the check that a model can learn the field when its image holds the answer.
    image: str = "camera"
    bev_pixels_per_metre: float = 2.5  # resolution of the "bev" image (160 x 200 pixels)

    # ------------------------------------------------------------------ layouts
    layout_weights: tuple[float, ...] = (0.25, 0.25, 0.25, 0.25)  # straight, curve, t_junction, four_way
    lane_count_weights: tuple[float, ...] = (0.45, 0.35, 0.2)  # 1, 2, 3 lanes in the ego's direction
    oncoming_lane_weights: tuple[float, ...] = (0.1, 0.5, 0.3, 0.1)  # 0..3 oncoming lanes, open roads
    lane_width: tuple[float, float] = (2.9, 3.8)  # metres
    shoulder_width: tuple[float, float] = (0.4, 3.0)  # metres, when a road has a shoulder
    no_shoulder_prob: float = 0.3  # kerb right at the outer lane's edge
    curve_radius: tuple[float, float] = (30.0, 250.0)  # metres, sampled log-uniformly
    curve_angle_deg: tuple[float, float] = (20.0, 90.0)  # how far a curve turns
    curve_start: tuple[float, float] = (-30.0, 50.0)  # metres from the ego to where the curve begins
    fillet_radius: tuple[float, float] = (3.0, 9.0)  # kerb corner radius at intersections
    junction_distance: tuple[float, float] = (2.0, 45.0)  # ego front bumper to the stop line
    # Scenes at the junction's mouth, where the route's branch is taken within the 4 s horizon
    # (from 45 m at urban speeds the turn often starts beyond it).
    near_junction_prob: float = 0.5  # share of intersection scenes drawn from near_junction_distance
    near_junction_distance: tuple[float, float] = (-3.0, 12.0)  # front bumper to stop line; < 0: past it
    # Counterfactual samples: the same scene (image, ego state, traffic) once per branch
    # reachable from the ego's lane, each with its command and its own expert, sharing a group id.
    counterfactual_prob: float = 0.5  # share of intersection scenes emitted as a counterfactual group
    # A branch joins the group only when its expert ends this far (m) from every other member's:
    # branches not taken within the horizon (far from the junction, waiting at a red light) look alike.
    counterfactual_separation: float = 1.0
    crosswalk_prob: float = 0.5  # zebra crossings at an intersection's mouths
    open_road_speed: tuple[float, float] = (11.0, 16.7)  # speed limits of straight and curved roads, m/s
    urban_speed: tuple[float, float] = (8.3, 13.9)  # speed limits at intersections, m/s

    # ------------------------------------------------------------------ traffic
    red_light_prob: float = 0.3  # the ego's signal is red at an intersection
    # A scene has at most one situation the expert reacts to: a lead, a blocker or a crossing.
    lead_prob: float = 0.45  # a vehicle ahead in the ego's lane
    lead_braking_prob: float = 0.3  # that vehicle brakes (1 to 3.5 m/s^2)
    blocker_prob: float = 0.1  # a stopped vehicle or barrier blocks the ego's lane (open roads)
    crossing_pedestrian_prob: float = 0.15  # a pedestrian crosses the route ahead
    oncoming_prob: float = 0.7  # traffic in each oncoming lane
    side_traffic_prob: float = 0.5  # traffic in each other lane of the ego's direction
    parked_prob: float = 0.4  # parked cars on a wide enough shoulder
    cyclist_prob: float = 0.2  # a cyclist on a wide enough shoulder
    cone_prob: float = 0.1  # a row of traffic cones on the shoulder
    sidewalk_pedestrian_prob: float = 0.5  # pedestrians walking beside urban roads
    stopped_ego_prob: float = 0.08  # the ego starts at rest

    # ------------------------------------------------------------------ commands
    command_distance: float = 20.0  # NAVSIM: route point this far ahead decides left/right on open roads
    command_lateral_threshold: float = 2.0  # NAVSIM: lateral offset (m) beyond which it is a turn
    unknown_command_prob: float = 0.05  # replace the command by "unknown"

    def __post_init__(self) -> None:
        if not isinstance(self.camera, CameraConfig):
            raise ValueError(
                f"SyntheticConfig.camera must be a CameraConfig, got {type(self.camera).__name__}"
            )
        if not isinstance(self.grid, FieldGrid):
            raise ValueError(f"SyntheticConfig.grid must be a FieldGrid, got {type(self.grid).__name__}")
        if self.image not in IMAGE_KINDS:
            raise ValueError(f"SyntheticConfig.image must be one of {IMAGE_KINDS}, got {self.image!r}")
        low, high = PIXELS_PER_METRE_RANGE
        if not low <= self.bev_pixels_per_metre <= high:
            raise ValueError(
                f"SyntheticConfig.bev_pixels_per_metre must lie in [{low:g}, {high:g}], got {self.bev_pixels_per_metre}"
            )
        if not isinstance(self.supersample, int) or not 1 <= self.supersample <= 4:
            raise ValueError(
                f"SyntheticConfig.supersample must be an integer in [1, 4], got {self.supersample!r}"
            )
        for name, length in (("layout_weights", 4), ("lane_count_weights", 3), ("oncoming_lane_weights", 4)):
            weights = getattr(self, name)
            if (
                len(weights) != length
                or any(not math.isfinite(w) or w < 0 for w in weights)
                or sum(weights) <= 0
            ):
                raise ValueError(
                    f"SyntheticConfig.{name} must be {length} non-negative weights with a positive sum, got {weights}"
                )
        for item in fields(self):
            value = getattr(self, item.name)
            if item.name.endswith("_prob") and not 0.0 <= value <= 1.0:
                raise ValueError(f"SyntheticConfig.{item.name} must lie in [0, 1], got {value}")
            if isinstance(value, tuple) and len(value) == 2 and not item.name.endswith("weights"):
                low, high = value
                minimum = -math.inf if item.name in ("curve_start", "near_junction_distance") else 0.0
                if not (math.isfinite(low) and math.isfinite(high) and minimum <= low <= high):
                    raise ValueError(
                        f"SyntheticConfig.{item.name} must be a range (low, high) with "
                        f"{'' if minimum == -math.inf else '0 <= '}low <= high, got {value}"
                    )
        if self.lane_width[0] < 2.6:
            raise ValueError(
                f"SyntheticConfig.lane_width must start at >= 2.6 m (the ego is 2.3 m wide), got {self.lane_width}"
            )
        if self.curve_radius[0] < 25.0:
            raise ValueError(f"SyntheticConfig.curve_radius must start at >= 25 m, got {self.curve_radius}")
        if self.curve_angle_deg[1] > 120.0:
            raise ValueError(
                f"SyntheticConfig.curve_angle_deg must end at <= 120 degrees, got {self.curve_angle_deg}"
            )
        if self.fillet_radius[0] < 2.0:
            raise ValueError(f"SyntheticConfig.fillet_radius must start at >= 2 m, got {self.fillet_radius}")
        situations = self.lead_prob + self.blocker_prob + self.crossing_pedestrian_prob
        if situations > 1.0 + 1e-9:
            raise ValueError(
                "SyntheticConfig.lead_prob + blocker_prob + crossing_pedestrian_prob must be <= 1 (a scene has "
                f"at most one of these situations), got {situations:g}"
            )
        if not self.counterfactual_separation > 0:
            raise ValueError(
                f"SyntheticConfig.counterfactual_separation must be positive, got {self.counterfactual_separation}"
            )
        if self.command_distance <= 0 or self.command_lateral_threshold <= 0:
            raise ValueError(
                "SyntheticConfig.command_distance and command_lateral_threshold must be positive"
            )
        if self.junction_distance[0] < 1.0:
            raise ValueError(
                f"SyntheticConfig.junction_distance must start at >= 1 m, got {self.junction_distance}"
            )
        if self.near_junction_distance[0] < -4.0:
            raise ValueError(
                "SyntheticConfig.near_junction_distance must start at >= -4 m (the ego's rear axle still "
                f"on its approach lane), got {self.near_junction_distance}"
            )
