"""Each risk cell's own view of the image: a learned map from image positions to grid cells.

Under the paper's reading (Sec. 3.3.2) the field comes from the risk latents' states ``H_r``
alone, so every cell must learn, inside the language model, to look up its own part of the
image. A random or small language model learns such lookups slowly: at the tiny preset's
initialisation each risk token spreads its attention almost evenly over the image tokens
(``benchmarks/bench_image_path.py``), so every cell reads the same mixture of the scene. Yet
the language model's states at the image tokens hold the map (a linear read-out recovers the
non-drivable mask of the top-down world at 0.998).

``ImageView`` gives the decoder that lookup directly. The language model's last states at
the image tokens, laid out on the image's token grid and resized to a fixed ``view_grid``,
are averaged per cell with weights of its own (a softmax over the view positions, uniform at
initialisation): for a fixed camera, where a ground cell appears in the image is fixed, so a
position-only map is the geometry a cell needs (an inverse perspective mapping, learned).
The cells' views are projected and added to the projected ``H_r`` before the decoder's
convolutions; the field loss then also trains the image states themselves, which the
trajectory queries attend to.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .precision import Float32LayerNorm, Float32Linear


class ImageView(nn.Module):
    """Map image-token states ``(B, d, h, w)`` to one view per cell ``(B, N, out_dim)``.

    Args:
        input_dim: width ``d`` of the image-token states.
        num_cells: cells ``N`` of the coarse grid (one view each).
        out_dim: width of each cell's projected view.
        view_grid: ``(rows, columns)`` every image's token grid is resized to (bilinear), so
            the learned map does not depend on the image's resolution.
        gain: multiplies the learned logits; Adam moves a parameter by about its learning rate
            per step, so the gain sets how fast a cell's weights can leave the uniform start.
    """

    def __init__(
        self,
        input_dim: int,
        num_cells: int,
        out_dim: int,
        view_grid: tuple[int, int] = (16, 16),
        gain: float = 4.0,
    ) -> None:
        super().__init__()
        self.view_grid = (int(view_grid[0]), int(view_grid[1]))
        self.gain = float(gain)
        self.norm = Float32LayerNorm(input_dim)
        self.logits = nn.Parameter(torch.zeros(num_cells, self.view_grid[0] * self.view_grid[1]))
        self.proj = Float32Linear(input_dim, out_dim)

    @torch.no_grad()
    def reset_parameters(self) -> None:
        self.norm.reset_parameters()
        self.logits.zero_()
        self.proj.reset_parameters()

    def weights(self) -> torch.Tensor:
        """``(N, rows, columns)`` each cell's weights over the view grid (each sums to 1)."""
        weights = torch.softmax(self.gain * self.logits.float(), dim=-1)
        return weights.view(-1, *self.view_grid)

    def forward(self, image_maps: list[torch.Tensor] | torch.Tensor) -> torch.Tensor:
        """``image_maps``: one ``(d, h, w)`` map per scene (a list, sizes may differ) or ``(B, d, h, w)``."""
        if not torch.is_tensor(image_maps) and len({tuple(m.shape) for m in image_maps}) == 1:
            image_maps = torch.stack(list(image_maps))  # one size: resize the batch at once
        if torch.is_tensor(image_maps):
            maps = F.interpolate(
                image_maps.float(), size=self.view_grid, mode="bilinear", align_corners=False
            )
        else:
            maps = torch.stack(
                [
                    F.interpolate(m.float()[None], size=self.view_grid, mode="bilinear", align_corners=False)[
                        0
                    ]
                    for m in image_maps
                ]
            )
        maps = self.norm(maps.flatten(2).transpose(1, 2))  # (B, V, d)
        views = torch.einsum("nv,bvd->bnd", self.weights().flatten(1), maps)
        return self.proj(views)
