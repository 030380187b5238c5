"""Open-loop planning metrics: displacement errors, collisions and leaving the road.

Pure tensor functions in NAVSIM's ego frame (origin at the rear axle, x forward, y left).
A plan is ``(K, 3)`` poses ``(x, y, heading)`` of the **rear axle** at ``t_k = 0.5 (k + 1)``
s. The ego footprint is NAVSIM's vehicle (Chrysler Pacifica): 5.176 m x 2.297 m, its
centre 1.461 m ahead of the rear axle (``EgoShape``).

These are open-loop checks on the poses as planned, one per future slice: they are not
NAVSIM's PDM score, which first tracks the plan with a controller and checks at 10 Hz.

- collision: the ego box at pose ``k`` overlaps (touching counts) an agent's box at
  future slice ``k``;
- off-road: a corner of the ego box at any pose lies outside every drivable-area polygon
  (NAVSIM's drivable-area rule, on corners); without polygons, a corner lies in a
  non-drivable cell of the raster.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from read_vla import geometry
from read_vla.conventions import EGO_LENGTH, EGO_REAR_TO_CENTER, EGO_WIDTH
from read_vla.field.grid import FieldGrid


@dataclass(frozen=True)
class EgoShape:
    """Footprint of the ego vehicle relative to its rear axle (NAVSIM's Pacifica by default)."""

    length: float = EGO_LENGTH  # metres, bumper to bumper
    width: float = EGO_WIDTH  # metres, without mirrors
    rear_axle_to_center: float = EGO_REAR_TO_CENTER  # metres from the rear axle forward to the box centre

    def __post_init__(self) -> None:
        if self.length <= 0 or self.width <= 0:
            raise ValueError(f"EgoShape needs a positive length and width, got {self.length} x {self.width}")


NAVSIM_EGO = EgoShape()


# ---------------------------------------------------------------------------- displacement
def _check_pair(prediction: torch.Tensor, target: torch.Tensor) -> None:
    if prediction.dim() != 3 or prediction.shape[-1] < 2:
        raise ValueError(f"prediction must have shape (N, K, 2 or 3), got {tuple(prediction.shape)}")
    if prediction.shape[:2] != target.shape[:2] or target.shape[-1] < 2:
        raise ValueError(
            f"target must match the prediction's (N, K) = {tuple(prediction.shape[:2])}, got {tuple(target.shape)}"
        )


def displacement_errors(prediction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Euclidean distance between predicted and expert positions, ``(N, K)`` metres.

    Args:
        prediction: ``(N, K, 2 or 3)`` planned poses (headings ignored).
        target: ``(N, K, 2 or 3)`` expert poses.
    """
    _check_pair(prediction, target)
    return torch.linalg.vector_norm(prediction[..., :2].double() - target[..., :2].double(), dim=-1)


def average_displacement_error(prediction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """ADE per scene, ``(N,)``: the displacement error averaged over the K poses."""
    return displacement_errors(prediction, target).mean(dim=-1)


def final_displacement_error(prediction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """FDE per scene, ``(N,)``: the displacement error of the last pose."""
    return displacement_errors(prediction, target)[:, -1]


# ---------------------------------------------------------------------------- boxes
def ego_boxes(poses: torch.Tensor, shape: EgoShape = NAVSIM_EGO) -> torch.Tensor:
    """Ego footprints ``(..., 5)`` of ``(x, y, heading, length, width)`` centred on the box.

    Args:
        poses: ``(..., 3)`` rear-axle poses ``(x, y, heading)``.
    """
    poses = poses.double()
    heading = poses[..., 2]
    cx = poses[..., 0] + shape.rear_axle_to_center * torch.cos(heading)
    cy = poses[..., 1] + shape.rear_axle_to_center * torch.sin(heading)
    size = torch.tensor([shape.length, shape.width], dtype=torch.float64).expand(*heading.shape, 2)
    return torch.cat([torch.stack([cx, cy, heading], dim=-1), size], dim=-1)


def box_corners(boxes: torch.Tensor) -> torch.Tensor:
    """Corners ``(..., 4, 2)`` of boxes ``(..., 5)`` in ``read_vla.geometry``'s order
    (front-left, rear-left, rear-right, front-right)."""
    return torch.from_numpy(geometry.box_corners(boxes.detach().double().cpu().numpy()))


def boxes_overlap(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Whether rotated boxes overlap (touching counts), by the separating-axis theorem.

    Args:
        a: ``(..., 5)`` boxes ``(x, y, heading, length, width)``.
        b: ``(..., 5)`` boxes, broadcastable against ``a``.

    Returns:
        ``(...)`` bool; a box with a NaN coordinate (padding) overlaps nothing
        (``read_vla.geometry.boxes_overlap``).
    """
    a, b = torch.broadcast_tensors(a.double(), b.double())
    return torch.from_numpy(geometry.boxes_overlap(a.cpu().numpy(), b.cpu().numpy()))


# ---------------------------------------------------------------------------- collisions
def collision_steps(
    trajectory: torch.Tensor,
    agent_boxes: torch.Tensor,
    agent_valid: torch.Tensor | None = None,
    shape: EgoShape = NAVSIM_EGO,
) -> torch.Tensor:
    """Which future steps put the ego box on an agent's box at the same time.

    Args:
        trajectory: ``(N, K, 3)`` planned rear-axle poses.
        agent_boxes: ``(N, A, K, 5)`` agents' boxes at the K future slices (pad with any box
            and mark it invalid).
        agent_valid: ``(N, A, K)`` bool; ``None`` treats every box as valid.
        shape: the ego footprint.

    Returns:
        ``(N, K)`` bool.
    """
    if trajectory.dim() != 3 or trajectory.shape[-1] != 3:
        raise ValueError(f"trajectory must have shape (N, K, 3), got {tuple(trajectory.shape)}")
    N, K, _ = trajectory.shape
    if agent_boxes.dim() != 4 or agent_boxes.shape[0] != N or agent_boxes.shape[2:] != (K, 5):
        raise ValueError(f"agent_boxes must have shape ({N}, A, {K}, 5), got {tuple(agent_boxes.shape)}")
    if agent_boxes.shape[1] == 0:
        return torch.zeros(N, K, dtype=torch.bool)
    ego = ego_boxes(trajectory, shape)[:, None]  # (N, 1, K, 5)
    hits = boxes_overlap(ego, agent_boxes)  # (N, A, K)
    if agent_valid is not None:
        if tuple(agent_valid.shape) != tuple(agent_boxes.shape[:3]):
            raise ValueError(
                f"agent_valid must have shape {tuple(agent_boxes.shape[:3])}, got {tuple(agent_valid.shape)}"
            )
        hits = hits & agent_valid.bool()
    return hits.any(dim=1)


def collides(
    trajectory: torch.Tensor,
    agent_boxes: torch.Tensor,
    agent_valid: torch.Tensor | None = None,
    shape: EgoShape = NAVSIM_EGO,
) -> torch.Tensor:
    """``(N,)`` bool: whether the plan overlaps any agent at any future step (``collision_steps``)."""
    return collision_steps(trajectory, agent_boxes, agent_valid, shape).any(dim=-1)


# ---------------------------------------------------------------------------- leaving the road
def ego_corners(trajectory: torch.Tensor, shape: EgoShape = NAVSIM_EGO) -> torch.Tensor:
    """Corners ``(..., K, 4, 2)`` of the ego footprint at every pose of ``(..., K, 3)``."""
    return box_corners(ego_boxes(trajectory, shape))


def offroad_polygons(
    trajectory: torch.Tensor, drivable_area: Sequence[torch.Tensor], shape: EgoShape = NAVSIM_EGO
) -> torch.Tensor:
    """Whether a single plan puts a corner of the ego box outside the drivable area.

    Args:
        trajectory: ``(K, 3)`` planned poses of one scene.
        drivable_area: the drivable polygons ``(V, 2)`` (their union is the drivable area).
        shape: the ego footprint.

    Returns:
        ``(K,)`` bool, one per pose. With no polygons every pose is off-road.
    """
    if trajectory.dim() != 2 or trajectory.shape[-1] != 3:
        raise ValueError(f"trajectory must have shape (K, 3), got {tuple(trajectory.shape)}")
    corners = ego_corners(trajectory, shape).reshape(-1, 2)  # (K * 4, 2)
    inside = torch.zeros(corners.shape[0], dtype=torch.bool)
    for polygon in drivable_area:
        polygon = torch.as_tensor(polygon, dtype=torch.float64)
        outside_box = (corners < polygon.min(dim=0).values).any(dim=-1) | (
            corners > polygon.max(dim=0).values
        ).any(dim=-1)
        candidates = ~inside & ~outside_box
        if candidates.any():
            inside[candidates] = torch.from_numpy(
                geometry.points_in_polygon(corners[candidates].numpy(), polygon.numpy())
            )
        if inside.all():
            break
    return ~inside.reshape(trajectory.shape[0], 4).all(dim=-1)


def offroad_raster(
    trajectory: torch.Tensor,
    non_drivable: torch.Tensor,
    grid: FieldGrid | None = None,
    shape: EgoShape = NAVSIM_EGO,
) -> torch.Tensor:
    """Whether each pose puts a corner of the ego box in a non-drivable cell of a raster.

    For data without drivable-area polygons. Corners outside the grid are not judged.

    Args:
        trajectory: ``(N, K, 3)`` planned poses.
        non_drivable: ``(N, H, W)`` bool raster on ``grid``.
        grid: the raster's grid (default 80 x 64 m at 1 m).

    Returns:
        ``(N, K)`` bool.
    """
    grid = grid or FieldGrid()
    if non_drivable.dim() != 3 or tuple(non_drivable.shape[1:]) != (grid.height, grid.width):
        raise ValueError(
            f"non_drivable must have shape (N, {grid.height}, {grid.width}), got {tuple(non_drivable.shape)}"
        )
    N, K, _ = trajectory.shape
    corners = ego_corners(trajectory, shape)  # (N, K, 4, 2)
    cells = grid.world_to_cell(corners)  # (N, K, 4, 2)
    inside = grid.contains(corners)
    rows = cells[..., 0].clamp(0, grid.height - 1)
    cols = cells[..., 1].clamp(0, grid.width - 1)
    batch = torch.arange(N)[:, None, None].expand(N, K, 4)
    hit = non_drivable.bool()[batch, rows, cols] & inside
    return hit.any(dim=-1)
