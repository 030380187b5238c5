"""Project-wide conventions shared by every package: commands, poses, the ego state's limits,
placeholder tokens.

This module imports nothing of the project so that ``data`` and ``model`` can both use it.
"""

from __future__ import annotations

# Shares of a synthetic build's scenes held out for validation and for test (NAVSIM and own
# records bring their own splits).
VAL_FRACTION = 0.1
TEST_FRACTION = 0.1

# The ego vehicle: NAVSIM's Chrysler Pacifica, its pose at the rear axle (nuplan-devkit
# nuplan/common/actor_state/vehicle_parameters.py, ``get_pacifica_parameters``).
EGO_LENGTH = 5.176  # m, bumper to bumper
EGO_WIDTH = 2.297  # m, without mirrors
EGO_WHEEL_BASE = 3.089  # m
EGO_REAR_TO_CENTER = 1.461  # m, rear axle forward to the box centre

# NAVSIM's PDM sub-scores, in its order: PDMS (v1) and EPDMS (v2) (navsim/evaluate/pdm_score.py).
PDM_V1_SUBSCORES = (
    "no_at_fault_collisions",
    "drivable_area_compliance",
    "ego_progress",
    "time_to_collision_within_bound",
    "comfort",
)
PDM_V2_SUBSCORES = (
    "no_at_fault_collisions",
    "drivable_area_compliance",
    "driving_direction_compliance",
    "traffic_light_compliance",
    "ego_progress",
    "time_to_collision_within_bound",
    "lane_keeping",
    "history_comfort",
    "two_frame_extended_comfort",
)

NUM_POSES = 8  # K: future poses per trajectory
POSE_DT = 0.5  # seconds between poses; pose k is at POSE_DT * (k + 1)

# NAVSIM's one-hot order of the driving command.
COMMANDS = ("turn left", "go straight", "turn right", "unknown")

# Case-insensitive synonyms accepted from users and record files.
COMMAND_SYNONYMS = {
    "turn left": "turn left",
    "left": "turn left",
    "go left": "turn left",
    "go straight": "go straight",
    "straight": "go straight",
    "forward": "go straight",
    "go forward": "go straight",
    "keep straight": "go straight",
    "turn right": "turn right",
    "right": "turn right",
    "go right": "turn right",
    "unknown": "unknown",
    "none": "unknown",
}

# The ego state a car can have: beyond these a value is a unit mistake, not a scene. Records,
# ``Planner.plan`` and ``read-vla infer`` all refuse it (``check_ego_state``).
MAX_SPEED = 70.0  # m/s (252 km/h)
MAX_ACCELERATION = 20.0  # m/s^2 (about 2 g)
# The planner plans forward driving; a small negative forward speed is a standstill's sensor noise.
MIN_FORWARD_SPEED = -0.5  # m/s

RISK_TOKEN = "<|risk_{}|>"  # risk latent placeholder i (Z_r)
TRAJ_TOKEN = "<|traj_{}|>"  # trajectory query placeholder m (Z_a)


def normalize_command(command: str) -> str:
    """Return the canonical command string for ``command`` (case-insensitive synonyms allowed).

    Raises:
        ValueError: naming the accepted commands when ``command`` is not one of them.
    """
    if not isinstance(command, str):
        raise ValueError(f"command must be a string, got {type(command).__name__}")
    key = " ".join(command.strip().lower().replace("_", " ").split())
    if key not in COMMAND_SYNONYMS:
        raise ValueError(
            f"unknown command {command!r}; use one of {', '.join(repr(c) for c in COMMANDS)} "
            f"(synonyms: left, straight, right)"
        )
    return COMMAND_SYNONYMS[key]


def check_ego_state(velocity, acceleration, where: str = "ego state") -> None:
    """Refuse an ego state no car has: ``(vx, vy)`` m/s and ``(ax, ay)`` m/s^2 in the ego frame.

    Raises:
        ValueError: naming ``where``, the value and the allowed range (``MAX_SPEED``,
            ``MIN_FORWARD_SPEED``, ``MAX_ACCELERATION``).
    """
    vx, vy = (float(v) for v in velocity)
    ax, ay = (float(a) for a in acceleration)
    speed, accel = (vx * vx + vy * vy) ** 0.5, (ax * ax + ay * ay) ** 0.5
    if speed > MAX_SPEED:
        raise ValueError(
            f"{where}: speed {speed:g} m/s exceeds {MAX_SPEED:g} m/s (252 km/h); velocities are in m/s"
        )
    if vx < MIN_FORWARD_SPEED:
        raise ValueError(
            f"{where}: forward speed {vx:g} m/s is below {MIN_FORWARD_SPEED:g} m/s; the planner plans forward "
            "driving (velocity is (vx, vy) in the ego frame, x forward)"
        )
    if accel > MAX_ACCELERATION:
        raise ValueError(
            f"{where}: acceleration {accel:g} m/s^2 exceeds {MAX_ACCELERATION:g} m/s^2 (about 2 g); "
            "accelerations are in m/s^2"
        )


def command_index(command: str) -> int:
    """Index of ``command`` in NAVSIM's one-hot order (left, forward, right, unknown)."""
    return COMMANDS.index(normalize_command(command))


def risk_tokens(num_risk_tokens: int) -> list[str]:
    """The ``num_risk_tokens`` risk-latent placeholder strings, in order."""
    return [RISK_TOKEN.format(i) for i in range(num_risk_tokens)]


def traj_tokens(num_queries: int) -> list[str]:
    """The ``num_queries`` trajectory-query placeholder strings, in order."""
    return [TRAJ_TOKEN.format(i) for i in range(num_queries)]


def placeholder_tokens(num_risk_tokens: int, num_queries: int) -> list[str]:
    """Risk tokens then trajectory queries: the assistant turn of every prompt."""
    return risk_tokens(num_risk_tokens) + traj_tokens(num_queries)


def add_placeholder_tokens(tokenizer, num_risk_tokens: int, num_queries: int) -> tuple[list[int], list[int]]:
    """Add the risk and trajectory placeholders to ``tokenizer`` as special tokens (idempotent).

    Returns:
        ``(risk_ids, traj_ids)``: the token ids, in placeholder order. A model whose
        embedding matrix is smaller than ``len(tokenizer)`` afterwards must be resized.
    """
    tokens = placeholder_tokens(num_risk_tokens, num_queries)
    missing = [t for t in tokens if t not in tokenizer.get_vocab()]
    if missing:
        tokenizer.add_special_tokens(
            {"additional_special_tokens": missing}, replace_extra_special_tokens=False
        )
    ids = tokenizer.convert_tokens_to_ids(tokens)
    return ids[:num_risk_tokens], ids[num_risk_tokens:]
