"""A rule-based (hand-designed) risk field: our stand-in for the dense control of Table 5.

The paper's "rule-based field" row supervises the decoder densely with FlowDrive's analytic
field (Jiang et al., 2025): a risk potential around agents plus a lane-attraction field that
pulls towards lane centrelines, used there as a structured BEV prior. FlowDrive's code is not
released, so this module does not reproduce it. It builds a classical driving-safety field in
the same spirit (fixed kernels, hand-picked amplitudes and decays) from exactly the inputs the
learned field is supervised with, and differs from FlowDrive's as follows:

* no lane attraction: the schema carries no lane centrelines for every row (the synthetic
  world and records have drivable polygons, NAVSIM rows a rasterised map), so the static
  term is a repulsion from non-drivable cells instead of an attraction to lanes;
* one agent kernel for every class (an anisotropic Gaussian stretched and shifted with the
  agent's speed), not class-specific potentials;
* sources combine as independent hazards (below), which keeps the value in ``[0, 1]`` like
  the learned field, rather than summed potentials.

``recipes/ablate.py``'s ``rule_based_target`` variant regresses these grid values
(``rule_based_values``) with the same decoder (``ReadVLAConfig.field_weight_dense``); the
README calls it a rule-based control, not FlowDrive's. The field:

* **Agents.** Each valid agent box ``(x, y, heading, length, width)`` at slice ``k`` emits an
  anisotropic Gaussian repulsion in its own frame (``a`` along the heading, ``c`` across)::

      P_n(p) = A_agent * exp(-(a - shift)^2 / (2 sigma_a^2) - c^2 / (2 sigma_c^2))
      sigma_a = max(length / 2 + long_margin + stretch_per_speed * |v|, min_spread)
      sigma_c = max(width / 2 + lat_margin, min_spread)
      shift   = shift_per_speed * |v| * sign(v . heading)

  so a moving agent's repulsion is stretched along its heading and pushed ahead of it, in
  the direction it drives (backwards for a reversing agent).
* **Boundary.** With ``d`` the distance from a cell centre to the nearest non-drivable cell
  centre (0 on non-drivable cells), ``B = A_boundary * exp(-d^2 / (2 boundary_spread^2))``.
  It is static, the same for every slice, and is cut to exactly 0 where it falls below
  ``boundary_cutoff`` (the distance is only searched that far).
* **Union.** Sources combine as independent hazards, ``R = 1 - (1 - B) * prod_n (1 - P_n)``,
  which stays in ``[0, 1]`` and is at least the largest single source.

``rule_based_values`` returns these values at the cell centres: the exact dense target.

Gaussian representation and its error
-------------------------------------
The field core (``GaussianRiskField``) is a sum of axis-aligned Gaussians on the cell
centres, so a rotated, elongated repulsion is expressed through the per-cell weights. Every
cell gets the same scale ``s = cell_sigma * resolution`` (clamped into the field's sigma
range); the Gaussian sum at the lattice is then the discrete convolution ``K * w``. Weights
start at ``P * resolution^2`` (the potential at the cell centre times the cell area, so the
sum approximates the potential) and are sharpened by ``fit_steps`` projected Van Cittert
iterations ``w <- clip(w + resolution^2 (P - K * w), 0, 1)``, which undo most of the blur
of width ``s``. Measured with the default constants on the default 1 m grid over random
scenes of 4.5 x 2 m-class agents, static and moving (``tests/field/test_rule_based.py``
pins these bounds), at points at least 2 m inside the grid:

* agents, on and between cell centres: at most 0.065, on the peaks, where the analytic
  value near 1 would need weights above the cap of 1; at most 0.02 where the potential is
  below 0.8; 2e-4 on average. Without the sharpening (``fit_steps=0``) the maximum is 0.15.
* boundary, at cell centres (the only places it is defined): at most 0.08 on the
  non-drivable cells along a straight edge and 0.12 at a convex corner, for the same
  reason (the field rounds the step from 1 to ``exp(-1 / 2)`` over one cell); below 0.02
  on the drivable cells next to it.

``s = 0.7`` cells keeps the comb ripple of a flat field below ``2 exp(-2 pi^2 0.7^2)`` ~
1.3e-4 per axis. Within about 2 cells of the grid's outer border no Gaussians exist beyond
it, so a value of 1 touching the border rounds down (to about 0.78 on an edge cell, 0.62 on
a corner cell). On grids coarser than 1 m the weight cap limits the representable value to
``1 / resolution^2``; the grid values from ``rule_based_values`` are exact at any resolution.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import torch
import torch.nn.functional as F

from .gaussian import GaussianRiskField
from .grid import FieldGrid


# ---------------------------------------------------------------------------- configuration
@dataclass(frozen=True)
class RuleBasedFieldConfig:
    """Every constant of the rule-based field (defaults suit cars on NAVSIM's 1 m grid)."""

    agent_amplitude: float = 1.0  # peak repulsion of one agent, dimensionless in (0, 1]
    long_margin: float = 0.5  # metres added to the half-length to get the along-heading spread
    lat_margin: float = 0.5  # metres added to the half-width to get the across-heading spread
    min_spread: float = 1.0  # floor on both agent spreads in metres (keeps small agents visible)
    stretch_per_speed: float = 0.3  # seconds: extra along-heading spread per m/s of agent speed
    shift_per_speed: float = 0.3  # seconds: forward shift of the repulsion centre per m/s of speed
    boundary_amplitude: float = 1.0  # boundary risk on a non-drivable cell, dimensionless in [0, 1]
    boundary_spread: float = 1.0  # metres: Gaussian decay of the boundary risk with distance
    boundary_cutoff: float = 1e-3  # boundary values below this fraction of the amplitude are 0
    cell_sigma: float = 0.7  # per-cell Gaussian scale of the representation, in cells
    fit_steps: int = 20  # sharpening iterations of the weights (0: plain sampling)

    def __post_init__(self) -> None:
        for item in fields(self):
            value = getattr(self, item.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"RuleBasedFieldConfig.{item.name} must be a finite number, got {value!r}")
        ranges = {
            "agent_amplitude": (0.0, 1.0, False),
            "boundary_amplitude": (0.0, 1.0, True),
            "boundary_cutoff": (0.0, 1.0, False),
        }
        for name, (low, high, low_inclusive) in ranges.items():
            value = getattr(self, name)
            if not ((value >= low if low_inclusive else value > low) and value <= high):
                bracket = "[" if low_inclusive else "("
                raise ValueError(
                    f"RuleBasedFieldConfig.{name} must lie in {bracket}{low}, {high}], got {value}"
                )
        for name in ("long_margin", "lat_margin", "stretch_per_speed", "shift_per_speed"):
            if getattr(self, name) < 0:
                raise ValueError(f"RuleBasedFieldConfig.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("min_spread", "boundary_spread", "cell_sigma"):
            if getattr(self, name) <= 0:
                raise ValueError(f"RuleBasedFieldConfig.{name} must be > 0, got {getattr(self, name)}")
        if not isinstance(self.fit_steps, int) or self.fit_steps < 0:
            raise ValueError(
                f"RuleBasedFieldConfig.fit_steps must be an integer >= 0, got {self.fit_steps!r}"
            )


# ---------------------------------------------------------------------------- input checks
def _check_agents(boxes, valid, velocities, num_slices: int | None = None):
    """Validate agent inputs; returns float32 boxes, bool valid and float32 velocities."""
    if not isinstance(boxes, torch.Tensor) or boxes.dim() != 4 or boxes.shape[-1] != 5:
        shape = tuple(boxes.shape) if isinstance(boxes, torch.Tensor) else type(boxes).__name__
        raise ValueError(
            f"boxes must be a tensor of shape (B, T, N, 5) of (x, y, heading, length, width), got {shape}"
        )
    B, T, N, _ = boxes.shape
    if num_slices is not None and T != num_slices:
        raise ValueError(f"boxes has {T} slices (dim 1) but the grid has num_slices={num_slices}")
    boxes = boxes.to(torch.float32)
    if not torch.isfinite(boxes).all():
        raise ValueError("boxes contains NaN or Inf")
    if (boxes[..., 3:] < 0).any():
        raise ValueError("boxes have a negative length or width (columns 3 and 4)")
    if valid is None:
        valid = torch.ones(B, T, N, dtype=torch.bool, device=boxes.device)
    elif not isinstance(valid, torch.Tensor) or tuple(valid.shape) != (B, T, N):
        shape = tuple(valid.shape) if isinstance(valid, torch.Tensor) else type(valid).__name__
        raise ValueError(f"valid must have shape (B, T, N) = {(B, T, N)} matching boxes, got {shape}")
    if velocities is None:
        velocities = torch.zeros(B, N, 2, device=boxes.device)
    elif not isinstance(velocities, torch.Tensor) or tuple(velocities.shape) != (B, N, 2):
        shape = tuple(velocities.shape) if isinstance(velocities, torch.Tensor) else type(velocities).__name__
        raise ValueError(f"velocities must have shape (B, N, 2) = {(B, N, 2)} matching boxes, got {shape}")
    velocities = velocities.to(device=boxes.device, dtype=torch.float32)
    if not torch.isfinite(velocities).all():
        raise ValueError("velocities contains NaN or Inf")
    return boxes, valid.to(device=boxes.device, dtype=torch.bool), velocities


def _check_non_drivable(non_drivable, grid: FieldGrid, batch_size: int | None) -> torch.Tensor:
    expected = (grid.height, grid.width)
    if (
        not isinstance(non_drivable, torch.Tensor)
        or non_drivable.dim() != 3
        or tuple(non_drivable.shape[1:]) != expected
    ):
        shape = (
            tuple(non_drivable.shape)
            if isinstance(non_drivable, torch.Tensor)
            else type(non_drivable).__name__
        )
        raise ValueError(
            f"non_drivable must have shape (B, {expected[0]}, {expected[1]}) for this grid, got {shape}"
        )
    if batch_size is not None and non_drivable.shape[0] != batch_size:
        raise ValueError(f"non_drivable has batch {non_drivable.shape[0]} but boxes have batch {batch_size}")
    if non_drivable.dtype != torch.bool:
        raise TypeError(f"non_drivable must be a bool mask, got dtype {non_drivable.dtype}")
    return non_drivable


# ---------------------------------------------------------------------------- agents
def agent_potential(
    points: torch.Tensor,
    boxes: torch.Tensor,
    valid: torch.Tensor | None = None,
    velocities: torch.Tensor | None = None,
    config: RuleBasedFieldConfig | None = None,
) -> torch.Tensor:
    """Union of the agents' anisotropic Gaussian repulsions at arbitrary points (exact).

    Args:
        points: ``(B, T, P, 2)`` query points ``(x, y)`` per slice, in metres.
        boxes: ``(B, T, N, 5)`` agent boxes ``(x, y, heading, length, width)`` per slice.
        valid: ``(B, T, N)`` bool; invalid boxes emit nothing. Default: all valid.
        velocities: ``(B, N, 2)`` agent velocities ``(vx, vy)`` in m/s, ego frame. Default 0.
        config: the constants; default ``RuleBasedFieldConfig()``.

    Returns:
        ``(B, T, P)`` float32 in ``[0, agent_amplitude]``: ``1 - prod_n (1 - P_n(p))``.
    """
    config = config or RuleBasedFieldConfig()
    boxes, valid, velocities = _check_agents(boxes, valid, velocities)
    B, T, N, _ = boxes.shape
    if points.dim() != 4 or tuple(points.shape[:2]) != (B, T) or points.shape[-1] != 2:
        raise ValueError(f"points must have shape (B, T, P, 2) = ({B}, {T}, P, 2), got {tuple(points.shape)}")
    points = points.to(device=boxes.device, dtype=torch.float32)
    survival = torch.ones(points.shape[:3], device=boxes.device)  # (B, T, P)
    if N == 0:
        return 1.0 - survival
    speed = torch.linalg.vector_norm(velocities, dim=-1)  # (B, N)
    px, py = points[..., 0], points[..., 1]
    for n in range(N):
        box = boxes[:, :, n]  # (B, T, 5)
        cos, sin = torch.cos(box[..., 2]), torch.sin(box[..., 2])  # (B, T)
        # The motion direction relative to the heading decides which way the repulsion leans.
        along_speed = velocities[:, None, n, 0] * cos + velocities[:, None, n, 1] * sin  # (B, T)
        direction = torch.where(along_speed < 0, -1.0, 1.0)
        v = speed[:, None, n]  # (B, 1)
        sigma_a = (0.5 * box[..., 3] + config.long_margin + config.stretch_per_speed * v).clamp_min(
            config.min_spread
        )
        sigma_c = (0.5 * box[..., 4] + config.lat_margin).clamp_min(config.min_spread)
        shift = config.shift_per_speed * v * direction  # (B, T)
        dx = px - box[..., 0, None]  # (B, T, P)
        dy = py - box[..., 1, None]
        a = dx * cos[..., None] + dy * sin[..., None] - shift[..., None]
        c = -dx * sin[..., None] + dy * cos[..., None]
        exponent = 0.5 * ((a / sigma_a[..., None]) ** 2 + (c / sigma_c[..., None]) ** 2)
        repulsion = config.agent_amplitude * torch.exp(-exponent) * valid[:, :, n, None]
        survival = survival * (1.0 - repulsion)
    return 1.0 - survival


# ---------------------------------------------------------------------------- boundary
def boundary_reach(config: RuleBasedFieldConfig) -> float:
    """Distance in metres beyond which the boundary term is cut to 0 (``< boundary_cutoff``)."""
    return config.boundary_spread * math.sqrt(2.0 * math.log(1.0 / config.boundary_cutoff))


def distance_to_mask(mask: torch.Tensor, grid: FieldGrid, max_distance: float) -> torch.Tensor:
    """Euclidean distance from every cell centre to the nearest masked cell centre.

    Exact up to ``max_distance``: every offset within that radius is tried. Cells outside the
    grid count as unmasked.

    Args:
        mask: ``(B, H, W)`` bool.
        grid: the field grid (its resolution converts cells to metres).
        max_distance: search radius in metres.

    Returns:
        ``(B, H, W)`` float32 metres; 0 on masked cells, ``inf`` where none lies within reach.
    """
    if mask.dim() != 3:
        raise ValueError(f"mask must have shape (B, H, W), got {tuple(mask.shape)}")
    radius = int(math.floor(max_distance / grid.resolution + 1e-9))
    B, H, W = mask.shape
    distance = torch.full((B, H, W), math.inf, device=mask.device)
    distance[mask] = 0.0
    if radius == 0 or not mask.any():
        return distance
    padded = F.pad(mask, (radius, radius, radius, radius), value=False)
    for di in range(-radius, radius + 1):
        for dj in range(-radius, radius + 1):
            d = grid.resolution * math.hypot(di, dj)
            if d == 0.0 or d > max_distance + 1e-9:
                continue
            shifted = padded[:, radius + di : radius + di + H, radius + dj : radius + dj + W]
            distance = torch.where(shifted, torch.clamp(distance, max=d), distance)
    return distance


def boundary_potential(
    non_drivable: torch.Tensor, grid: FieldGrid, config: RuleBasedFieldConfig | None = None
) -> torch.Tensor:
    """Boundary risk rising toward non-drivable cells (static over time).

    Args:
        non_drivable: ``(B, H, W)`` bool, True on non-drivable cells.
        grid: the field grid.
        config: the constants; default ``RuleBasedFieldConfig()``.

    Returns:
        ``(B, H, W)`` float32: ``A_boundary * exp(-d^2 / (2 boundary_spread^2))``, 0 beyond
        ``boundary_reach(config)``.
    """
    config = config or RuleBasedFieldConfig()
    non_drivable = _check_non_drivable(non_drivable, grid, None)
    distance = distance_to_mask(non_drivable, grid, boundary_reach(config))
    value = config.boundary_amplitude * torch.exp(-0.5 * (distance / config.boundary_spread) ** 2)
    return torch.where(torch.isfinite(distance), value, torch.zeros_like(value))


# ---------------------------------------------------------------------------- the field
def rule_based_values(
    grid: FieldGrid,
    boxes: torch.Tensor,
    valid: torch.Tensor | None = None,
    velocities: torch.Tensor | None = None,
    non_drivable: torch.Tensor | None = None,
    config: RuleBasedFieldConfig | None = None,
) -> torch.Tensor:
    """The analytic rule-based field at every cell centre of every slice (the dense target).

    Args:
        grid: the field grid.
        boxes: ``(B, T, N, 5)`` future agent boxes per slice (``T = grid.num_slices``; N may be 0).
        valid: ``(B, T, N)`` bool, default all valid.
        velocities: ``(B, N, 2)`` agent velocities in m/s, default 0 (static agents).
        non_drivable: ``(B, H, W)`` bool, or None for no boundary term.
        config: the constants; default ``RuleBasedFieldConfig()``.

    Returns:
        ``(B, T, H, W)`` float32 in ``[0, 1]``.
    """
    config = config or RuleBasedFieldConfig()
    boxes, valid, velocities = _check_agents(boxes, valid, velocities, grid.num_slices)
    B, T = boxes.shape[:2]
    H, W = grid.height, grid.width
    centers = grid.cell_centers(device=boxes.device).reshape(1, 1, H * W, 2).expand(B, T, H * W, 2)
    agents = agent_potential(centers, boxes, valid, velocities, config).reshape(B, T, H, W)
    if non_drivable is None:
        return agents
    boundary = boundary_potential(_check_non_drivable(non_drivable, grid, B).to(boxes.device), grid, config)
    return 1.0 - (1.0 - agents) * (1.0 - boundary[:, None])


def representation_sigma(
    grid: FieldGrid, config: RuleBasedFieldConfig, sigma_min: float, sigma_max: float
) -> float:
    """The per-cell Gaussian scale in metres: ``cell_sigma * resolution`` within the sigma range."""
    return min(max(config.cell_sigma * grid.resolution, sigma_min), sigma_max)


def _lattice_matrix(count: int, sigma: float, resolution: float, device) -> torch.Tensor:
    """``(count, count)``: the 1-D normalised Gaussian between every pair of cell centres on one axis."""
    offsets = torch.arange(count, device=device, dtype=torch.float64) * resolution
    distance = offsets[:, None] - offsets[None, :]
    matrix = torch.exp(-0.5 * (distance / sigma) ** 2) / (math.sqrt(2.0 * math.pi) * sigma)
    return matrix.to(torch.float32)


def fit_weights(values: torch.Tensor, grid: FieldGrid, sigma: float, steps: int = 20) -> torch.Tensor:
    """Weights in ``[0, 1]`` whose Gaussian sum (uniform scale ``sigma``) reproduces ``values``.

    Starts from ``values * resolution^2`` and runs ``steps`` projected Van Cittert iterations
    ``w <- clip(w + resolution^2 (values - K * w), 0, 1)``, with ``K * w = Gx w Gy`` the exact
    Gaussian sum at the cell centres (``Gx``, ``Gy`` the 1-D Gaussians between all rows and
    all columns; the axis-aligned Gaussian factorises). See the module docstring for the
    accuracy this reaches.

    Args:
        values: ``(B, T, H, W)`` target field values at the cell centres.
        grid: the field grid.
        sigma: the per-cell scale in metres (same along x and y).
        steps: number of sharpening iterations; 0 returns the clipped initial weights.

    Returns:
        ``(B, T, H, W)`` float32 weights.
    """
    _, _, H, W = values.shape
    area = grid.resolution**2
    rows = _lattice_matrix(H, sigma, grid.resolution, values.device)  # (H, H)
    cols = _lattice_matrix(W, sigma, grid.resolution, values.device)  # (W, W)
    target = values.to(torch.float32)
    weight = (target * area).clamp(0.0, 1.0)
    for _ in range(steps):
        lattice = rows @ weight @ cols  # (B, T, H, W): the field of `weight` at every cell centre
        weight = (weight + area * (target - lattice)).clamp(0.0, 1.0)
    return weight


def rule_based_parameters(
    grid: FieldGrid,
    boxes: torch.Tensor,
    valid: torch.Tensor | None = None,
    velocities: torch.Tensor | None = None,
    non_drivable: torch.Tensor | None = None,
    config: RuleBasedFieldConfig | None = None,
    sigma_min: float = 0.25,
    sigma_max: float = 3.0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(weight, sigma_x, sigma_y)`` of a ``GaussianRiskField`` approximating the rule-based field.

    Args:
        grid, boxes, valid, velocities, non_drivable, config: as for ``rule_based_values``.
        sigma_min, sigma_max: the sigma range of the field these parameters will build.

    Returns:
        Three ``(B, T, H, W)`` float32 tensors: weights in ``[0, 1]`` and sigmas in metres
        within ``[sigma_min, sigma_max]`` (one scale for every cell, see the module docstring).
    """
    config = config or RuleBasedFieldConfig()
    if not 0 < sigma_min <= sigma_max:
        raise ValueError(f"need 0 < sigma_min <= sigma_max, got sigma_min={sigma_min}, sigma_max={sigma_max}")
    values = rule_based_values(grid, boxes, valid, velocities, non_drivable, config)
    sigma = representation_sigma(grid, config, sigma_min, sigma_max)
    weight = fit_weights(values, grid, sigma, config.fit_steps)
    sigmas = torch.full_like(weight, sigma)
    return weight, sigmas, sigmas.clone()


def rule_based_field(
    grid: FieldGrid,
    boxes: torch.Tensor,
    valid: torch.Tensor | None = None,
    velocities: torch.Tensor | None = None,
    non_drivable: torch.Tensor | None = None,
    config: RuleBasedFieldConfig | None = None,
    sigma_min: float = 0.25,
    sigma_max: float = 3.0,
) -> GaussianRiskField:
    """The rule-based field as a ``GaussianRiskField`` (for queries and refinement).

    Arguments as for ``rule_based_parameters``; returns a field of batch ``B``.
    """
    weight, sigma_x, sigma_y = rule_based_parameters(
        grid, boxes, valid, velocities, non_drivable, config, sigma_min, sigma_max
    )
    return GaussianRiskField(grid, weight, sigma_x, sigma_y, sigma_min=sigma_min, sigma_max=sigma_max)
