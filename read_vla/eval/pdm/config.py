"""Every constant of the PDM score in one place, with the file of the official code it comes from.

Numbers are NAVSIM's (autonomousvision/navsim, v2.2 line) and nuplan-devkit's (v1.2); see
``NAVSIM_SCORING_FACTS.md`` for what they do.
"""

from __future__ import annotations

from dataclasses import dataclass

from read_vla.conventions import EGO_LENGTH, EGO_REAR_TO_CENTER, EGO_WHEEL_BASE, EGO_WIDTH

# ---------------------------------------------------------------------------- time
# navsim/planning/script/config/common/... proposal_sampling: 40 poses at 0.1 s (4 s).
INTERVAL = 0.1  # s between simulated states
NUM_STEPS = 40  # simulated steps; NUM_STEPS + 1 states including t = 0
PLAN_DT = 0.5  # s between the plan's poses


# State vector layout: navsim .../pdm_planner/utils/pdm_enums.py (StateIndex).
X, Y, HEADING, VX, VY, AX, AY, STEER, STEER_RATE, YAW_RATE, YAW_ACCEL = range(11)
STATE_SIZE = 11


@dataclass(frozen=True)
class Vehicle:
    """The ego: nuplan/common/actor_state/vehicle_parameters.py ``get_pacifica_parameters``."""

    length: float = EGO_LENGTH  # m
    width: float = EGO_WIDTH  # m
    wheel_base: float = EGO_WHEEL_BASE  # m
    rear_axle_to_center: float = EGO_REAR_TO_CENTER  # m, rear axle forward to the box centre


PACIFICA = Vehicle()


@dataclass(frozen=True)
class TrackerConfig:
    """Batch LQR: navsim .../pdm_planner/simulation/batch_lqr.py (defaults of ``BatchLQRTracker``)."""

    q_longitudinal: float = 10.0
    r_longitudinal: float = 1.0
    q_lateral: tuple[float, float, float] = (1.0, 10.0, 0.0)  # lateral error, heading error, steering
    r_lateral: float = 1.0
    tracking_horizon: int = 10  # steps
    jerk_penalty: float = 1e-4
    curvature_rate_penalty: float = 1e-2
    stopping_proportional_gain: float = 0.5
    stopping_velocity: float = 0.2  # m/s
    # batch_lqr_utils.py INITIAL_CURVATURE_PENALTY
    initial_curvature_penalty: float = 1e-10


@dataclass(frozen=True)
class BicycleConfig:
    """Kinematic bicycle: navsim .../simulation/batch_kinematic_bicycle.py defaults."""

    max_steering_angle: float = 1.0471975511965976  # pi / 3
    accel_time_constant: float = 0.2  # s
    steering_angle_time_constant: float = 0.05  # s


@dataclass(frozen=True)
class IDMConfig:
    """PDM-Closed's IDM: navsim/planning/metric_caching/metric_cache_processor.py."""

    speed_limit_fractions: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8, 1.0)
    fallback_target_velocity: float = 15.0  # m/s, when the lane has no speed limit
    min_gap_to_lead_agent: float = 1.0  # m
    headway_time: float = 1.5  # s
    accel_max: float = 1.5  # m/s^2
    decel_max: float = 3.0  # m/s^2
    lateral_offsets: tuple[float, ...] = (-1.0, 1.0)  # m, extra paths beside the centreline
    map_radius: float = 100.0  # m, objects farther from the ego centre are ignored
    leading_agent_update_rate: int = 2  # pdm_generator.py: leading agents searched every 2 steps
    trajectory_steps: int = 50  # the planner's own horizon (5 s) sizes its driving corridor


@dataclass(frozen=True)
class ScorerConfig:
    """navsim .../pdm_planner/scoring/pdm_scorer.py ``PDMScorerConfig`` and pdm_scorer_utils.py."""

    progress_weight: float = 5.0
    ttc_weight: float = 5.0
    comfort_weight: float = 2.0  # v1 (navsim v1.1 ``comfortable_weight``)
    lane_keeping_weight: float = 2.0
    history_comfort_weight: float = 2.0
    two_frame_extended_comfort_weight: float = 2.0
    driving_direction_horizon: float = 1.0  # s
    driving_direction_compliance_threshold: float = 2.0  # m
    driving_direction_violation_threshold: float = 6.0  # m
    stopped_speed_threshold: float = 5e-3  # m/s, TTC skips a nearly stopped ego
    collision_ego_stopped_speed: float = 5e-2  # m/s, pdm_scorer_utils.get_collision_type
    track_stopped_speed: float = 5e-3  # m/s, nuplan idm/utils.py is_track_stopped
    future_collision_horizon_window: float = 1.0  # s (TTC)
    ttc_shift_stride: int = 3  # TTC looks 0, 0.3, 0.6, 0.9 s ahead
    progress_distance_threshold: float = 5.0  # m
    lane_keeping_deviation_limit: float = 0.5  # m
    lane_keeping_horizon_window: float = 2.0  # s
    # nuplan idm/utils.py is_agent_ahead / is_agent_behind
    agent_ahead_angle_deg: float = 20.0
    agent_behind_angle_deg: float = 150.0
    static_object_collision_score: float = 0.5


# pdm_comfort_metrics.py: strict bounds of the comfort metric.
MAX_ABS_MAG_JERK = 8.37  # m/s^3
MAX_ABS_LAT_ACCEL = 4.89  # m/s^2
MAX_LON_ACCEL = 2.40  # m/s^2
MIN_LON_ACCEL = -4.05  # m/s^2
MAX_ABS_YAW_ACCEL = 1.93  # rad/s^2
MAX_ABS_LON_JERK = 4.13  # m/s^3
MAX_ABS_YAW_RATE = 0.95  # rad/s
# pdm_comfort_metrics.py: two-frame extended comfort RMS bounds.
EC_ACCELERATION = 0.7  # m/s^2
EC_JERK = 0.5  # m/s^3
EC_YAW_RATE = 0.1  # rad/s
EC_YAW_ACCEL = 0.1  # rad/s^2
# metric_cache_processor.py: past_human_trajectory covers 1.5 s before t = 0.
HISTORY_SECONDS = 1.5
# scene_aggregator.py / run_pdm_score_one_stage.py: frames at most 0.55 s apart are adjacent.
ADJACENT_GAP_S = 0.55

VEHICLE_TYPES = ("vehicle", "pedestrian", "bicycle")  # nuplan AGENT_TYPES (dynamic tracks)

# Default instances (module-level so signatures can name them).
TRACKER = TrackerConfig()
BICYCLE = BicycleConfig()
IDM = IDMConfig()
SCORER = ScorerConfig()
