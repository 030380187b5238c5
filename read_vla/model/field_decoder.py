"""The risk-field decoder: hidden states or a BEV feature map -> Gaussian field parameters.

Sec. 3.3.2: the risk latents' output states ``H_r`` are decoded into the field ``R``. The
``Nr`` states tile a coarse BEV grid row by row (token ``n`` sits at row ``n // w``, column
``n % w``; rows run along x, columns along y, as the field grid), and convolutions upsample
that grid to the field's ``H x W`` cells, predicting ``(w, sigma_x, sigma_y)`` for each of the
``T`` slices (Eq. 1-2). The same decoder takes a BEV feature map ``(B, C, h, w)`` directly,
which is how an end-to-end BEV planner uses it (Sec. 3.3.1).

Reading risk states takes two steps before the convolutions. The scene moves the states of
a risk token little against what it always holds (its own embedding: at initialisation of
the tiny preset the scene spread is 7% of a state's norm), and mostly in a direction the
tokens share. So each token's state is first standardised per feature by running
statistics over training batches (``TokenStandardizer``), and then projected by weights of
its own cell (``cell_projection``) after the shared projection: a cell reads its part of the
scene from a state that holds the whole scene. ``benchmarks/bench_image_path.py`` measures
both on frozen risk states.

The decoder runs in float32 even under bf16 autocast: the Gaussian scales enter the field as
``1 / sigma^2`` and bf16 rounding of them is visible in the field values. Its layers compute in float32 even when
an engine stores their weights in bf16 (``read_vla.model.precision``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from read_vla.field import FieldGrid, GaussianRiskField

from .image_view import ImageView
from .precision import Float32Conv2d, Float32GroupNorm, Float32LayerNorm, Float32Linear
from .standardizer import TokenStandardizer


def _group_count(channels: int, preferred: int = 8) -> int:
    """Largest divisor of ``channels`` not above ``preferred`` (GroupNorm needs one)."""
    for groups in range(min(preferred, channels), 0, -1):
        if channels % groups == 0:
            return groups
    return 1


class _UpBlock(nn.Module):
    """2x bilinear upsampling, then conv 3x3 -> GroupNorm -> GELU."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.conv = Float32Conv2d(in_channels, out_channels, kernel_size=3, padding=1)
        self.norm = Float32GroupNorm(_group_count(out_channels), out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, C, h, w) -> (B, C', 2h, 2w)
        x = F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)
        return F.gelu(self.norm(self.conv(x)))


class RiskFieldDecoder(nn.Module):
    """Decode risk states or a BEV map into a ``GaussianRiskField`` (Eq. 1-2).

    Args:
        input_dim: width ``d`` of the risk hidden states, or channels ``C`` of a BEV map.
        grid: the field grid (``T`` slices of ``H x W`` cells).
        channels: feature widths at each resolution, from the coarse grid up; the decoder
            doubles the resolution ``len(channels) - 1`` times.
        token_grid: ``(h, w)`` coarse grid that ``Nr = h * w`` risk states tile, row by row.
        sigma_min, sigma_max: range the predicted scales are mapped into (metres).
        initial_weight: the field weight every cell predicts at initialisation; a small value
            starts from a near-empty field, which the sparsity prior (Eq. 5) favours anyway.
        standardize_tokens: standardise risk states per token and feature by running
            statistics before the shared projection (``TokenStandardizer``).
        cell_projection: after the shared projection, a ``C0 x C0`` linear map and a bias of
            each token's own cell (identity and zero at initialisation).
        image_view: also read the image-token states, through each cell's learned view of
            the image (``ImageView``), added to the projected risk states; ``forward`` then
            needs ``image_maps``. ``image_dim`` is their width (default ``input_dim``).
    """

    def __init__(
        self,
        input_dim: int,
        grid: FieldGrid,
        channels: Sequence[int] = (256, 128, 64, 32),
        token_grid: tuple[int, int] = (10, 8),
        sigma_min: float = 0.25,
        sigma_max: float = 3.0,
        initial_weight: float = 0.02,
        standardize_tokens: bool = False,
        cell_projection: bool = False,
        image_view: bool = False,
        image_dim: int | None = None,
    ) -> None:
        super().__init__()
        if not 0 < sigma_min <= sigma_max:
            raise ValueError(f"need 0 < sigma_min <= sigma_max, got {sigma_min}, {sigma_max}")
        if not 0 < initial_weight < 1:
            raise ValueError(f"initial_weight must lie in (0, 1), got {initial_weight}")
        channels = list(channels)
        if not channels:
            raise ValueError("channels must hold at least one width")
        self.grid = grid
        self.input_dim = int(input_dim)
        self.token_grid = (int(token_grid[0]), int(token_grid[1]))
        self.sigma_min = float(sigma_min)
        self.sigma_max = float(sigma_max)
        self.initial_weight = float(initial_weight)
        self.input_norm = Float32LayerNorm(input_dim)
        self.input_proj = Float32Linear(input_dim, channels[0])
        num_tokens = self.token_grid[0] * self.token_grid[1]
        self.standardizer = TokenStandardizer(num_tokens, input_dim) if standardize_tokens else None
        if cell_projection:
            self.cell_weight = nn.Parameter(torch.empty(num_tokens, channels[0], channels[0]))
            self.cell_bias = nn.Parameter(torch.empty(num_tokens, channels[0]))
        else:
            self.register_parameter("cell_weight", None)
            self.register_parameter("cell_bias", None)
        self.image_view = ImageView(image_dim or input_dim, num_tokens, channels[0]) if image_view else None
        self.blocks = nn.ModuleList(_UpBlock(a, b) for a, b in zip(channels[:-1], channels[1:]))
        # One output per slice and parameter: (weight, sigma_x, sigma_y) x T.
        self.output = Float32Conv2d(channels[-1], 3 * grid.num_slices, kernel_size=1)
        self.reset_parameters()

    @torch.no_grad()
    def reset_parameters(self) -> None:
        """Default init, with the output layer set so every cell starts at ``initial_weight``."""
        self.input_norm.reset_parameters()
        self.input_proj.reset_parameters()
        if self.standardizer is not None:
            self.standardizer.reset_parameters()
        if self.cell_weight is not None:
            self.cell_weight.copy_(torch.eye(self.cell_weight.shape[-1]).expand_as(self.cell_weight))
            self.cell_bias.zero_()
        if self.image_view is not None:
            self.image_view.reset_parameters()
        for block in self.blocks:
            block.conv.reset_parameters()
            block.norm.reset_parameters()
        self.output.reset_parameters()
        T = self.grid.num_slices
        # Small output weights: the field starts almost uniform, so early gradients come from
        # the constraints rather than from a random initial landscape.
        self.output.weight.mul_(0.1)
        self.output.bias.zero_()
        self.output.bias[:T] = math.log(self.initial_weight / (1.0 - self.initial_weight))

    def forward(self, features: torch.Tensor, image_maps=None, parts: str = "field"):
        """Decode a batch into its risk field.

        Args:
            features: either risk hidden states ``(B, Nr, d)`` with ``Nr = h * w`` of
                ``token_grid``, or a BEV feature map ``(B, C, h', w')`` with ``C == input_dim``
                (rows along x, columns along y); a map whose upsampled size differs from the
                field grid is resized bilinearly to it.
            image_maps: with ``image_view``, each scene's image-token states on the image's
                token grid: a list of ``(d, h, w)`` or a ``(B, d, h, w)`` tensor.
            parts: ``"field"``, ``"coarse_map"`` (the ``(B, C0, h, w)`` map before the
                upsampling, which a head may read) or ``"both"`` (``(field, coarse_map)``).
                Every part goes through this call, so hooks and sharding wrappers see it.

        Returns:
            ``GaussianRiskField`` with ``(B, T, H, W)`` float32 parameters: weight in (0, 1),
            sigmas in ``(sigma_min, sigma_max)``; or the coarse map, or both, as ``parts`` asks.
        """
        if parts not in ("field", "coarse_map", "both"):
            raise ValueError(f"parts must be 'field', 'coarse_map' or 'both', got {parts!r}")
        coarse = self.coarse_map(features, image_maps)
        if parts == "coarse_map":
            return coarse
        field = self.decode(coarse)
        return (field, coarse) if parts == "both" else field

    def coarse_parameters(self) -> list[nn.Parameter]:
        """The weights ``coarse_map`` uses (everything before the upsampling)."""
        modules = [self.input_norm, self.input_proj, self.image_view]
        parameters = [p for m in modules if m is not None for p in m.parameters()]
        return parameters + [p for p in (self.cell_weight, self.cell_bias) if p is not None]

    def coarse_map(self, features: torch.Tensor, image_maps=None) -> torch.Tensor:
        """The decoder's input on the coarse grid, ``(B, C0, h, w)`` float32 (``forward``'s first half)."""
        with torch.autocast(device_type=features.device.type, enabled=False):
            return self._coarse_map(features.float(), image_maps)

    def decode(self, x: torch.Tensor) -> GaussianRiskField:
        """Upsample a coarse map ``(B, C0, h, w)`` into the field (``forward``'s second half)."""
        with torch.autocast(device_type=x.device.type, enabled=False):
            x = x.float()
            for block in self.blocks:
                x = block(x)
            H, W = self.grid.height, self.grid.width
            if tuple(x.shape[-2:]) != (H, W):
                x = F.interpolate(x, size=(H, W), mode="bilinear", align_corners=False)
            raw = self.output(x)  # (B, 3T, H, W)
            B, T = raw.shape[0], self.grid.num_slices
            raw = raw.view(B, 3, T, H, W)
            weight = torch.sigmoid(raw[:, 0])
            span = self.sigma_max - self.sigma_min
            sigma_x = self.sigma_min + span * torch.sigmoid(raw[:, 1])
            sigma_y = self.sigma_min + span * torch.sigmoid(raw[:, 2])
            return GaussianRiskField(
                self.grid, weight, sigma_x, sigma_y, self.sigma_min, self.sigma_max, validate=False
            )

    def _coarse_map(self, features: torch.Tensor, image_maps=None) -> torch.Tensor:
        if features.dim() == 3:
            B, N, d = features.shape
            h, w = self.token_grid
            if N != h * w or d != self.input_dim:
                raise ValueError(
                    f"risk states must have shape (B, {h * w}, {self.input_dim}) for a {h} x {w} token grid, "
                    f"got {tuple(features.shape)}"
                )
            if self.standardizer is not None:
                features = self.standardizer(features)
            x = self.input_proj(self.input_norm(features))  # (B, Nr, C0)
            if self.image_view is not None:
                if image_maps is None or len(image_maps) != B:
                    raise ValueError(
                        "this decoder reads the image (image_view): pass image_maps, one (d, h, w) map "
                        f"of image-token states per scene ({B})"
                    )
                x = x + self.image_view(image_maps)
            if self.cell_weight is not None:  # each cell's own map: float32, as the layers
                x = torch.einsum("bnc,ncd->bnd", x, self.cell_weight.float()) + self.cell_bias.float()
            return x.transpose(1, 2).reshape(B, -1, h, w)
        if features.dim() == 4:
            if self.image_view is not None:
                raise ValueError(
                    "this decoder reads the image through its risk cells (image_view); a BEV map has its "
                    "own cells: build the decoder with image_view=False to decode a BEV map"
                )
            if features.shape[1] != self.input_dim:
                raise ValueError(
                    f"a BEV feature map must have {self.input_dim} channels (B, C, h, w), "
                    f"got {tuple(features.shape)}"
                )
            x = features.permute(0, 2, 3, 1)  # (B, h, w, C): the same per-cell projection as tokens
            x = self.input_proj(self.input_norm(x))
            return x.permute(0, 3, 1, 2).contiguous()
        raise ValueError(
            f"features must be risk states (B, Nr, d) or a BEV map (B, C, h, w), got {tuple(features.shape)}"
        )
