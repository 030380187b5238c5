"""Float32 math in the heads and float32 trainable weights, whatever the training engine casts.

The project's dtype convention (defined here): the field decoder, the trajectory head and every
loss compute in float32; the frozen backbone may be stored in bf16. Three engines store
weights in other dtypes than the model was built with:

- plain bf16 autocast (``mixed_precision: bf16`` on one GPU) keeps every weight as built and
  casts per operation: the heads disable autocast and see their own float32 weights;
- FSDP2 with a bf16 ``MixedPrecisionPolicy`` all-gathers every weight, the heads' too, in bf16
  for the forward pass;
- DeepSpeed's bf16 mode calls ``module.bfloat16()`` on the whole planner (its optimizer keeps
  float32 master copies).

The layers below compute in float32 from whatever their weights are stored in (a cast of a
float32 tensor is free; a bf16 weight is widened, and its gradient flows back through the
cast). They are ordinary ``nn.Linear`` / ``nn.Conv2d`` / ``nn.LayerNorm`` / ``nn.GroupNorm``
subclasses, so state-dict keys do not change, and each weight is read inside its own module's
call, where ZeRO-3 has gathered it.

``upcast_trainable`` stores the backbone weights that train in float32 (master weights):
AdamW updates of a few 1e-5 vanish when added to bf16 weights of magnitude 1e-2, and FSDP2
wants one dtype among the trainable weights it shards together.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def _float(tensor: torch.Tensor | None) -> torch.Tensor | None:
    return None if tensor is None else tensor.float()


class Float32Linear(nn.Linear):
    """``nn.Linear`` computing in float32 (input and weights widened when stored narrower)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.linear(x.float(), self.weight.float(), _float(self.bias))


class Float32Conv2d(nn.Conv2d):
    """``nn.Conv2d`` computing in float32."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self._conv_forward(x.float(), self.weight.float(), _float(self.bias))


class Float32LayerNorm(nn.LayerNorm):
    """``nn.LayerNorm`` computing in float32."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.layer_norm(
            x.float(), self.normalized_shape, _float(self.weight), _float(self.bias), self.eps
        )


class Float32GroupNorm(nn.GroupNorm):
    """``nn.GroupNorm`` computing in float32."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.group_norm(x.float(), self.num_groups, _float(self.weight), _float(self.bias), self.eps)


def upcast_trainable(language_model: nn.Module | None, visual: nn.Module) -> int:
    """Store the trainable parts of a low-precision backbone in float32; returns weights widened.

    A part is widened whole (not weight by weight), so a forward pass without autocast still
    meets one dtype inside it: the language model when it trains (``full`` mode; pass it as
    ``language_model``), the whole vision tower when any of its weights train (Qwen3-VL casts
    pixels to the patch embedding's dtype and image features to the text embeddings' dtype).
    Adapters (LoRA, token rows) are float32 already: peft builds them so.
    """
    widened = 0
    for part in (language_model, visual):
        if part is None or not any(p.requires_grad for p in part.parameters()):
            continue
        for parameter in part.parameters():
            if parameter.is_floating_point() and parameter.dtype != torch.float32:
                parameter.data = parameter.data.float()
                widened += parameter.numel()
    return widened
