"""Running standardisation of hidden states per token and feature, for the heads that read them.

A pretrained or random backbone gives each placeholder token a state dominated by what the
token always holds; the scene moves it little (7% of its norm at the tiny preset's
initialisation). A head that reads such states directly needs weights far larger along the
scene's directions than along the rest before the scene reaches its output. Standardising
each ``(token, feature)`` by statistics over training batches hands it the scene at unit scale.
"""

from __future__ import annotations

import torch
from torch import nn


class TokenStandardizer(nn.Module):
    """Standardise each ``(token, feature)`` of ``(B, N, d)`` states by running statistics.

    In training, every call folds the batch's mean and variance into running ones (a
    cumulative average over the first ``1 / momentum`` calls, then an exponential one with
    rate ``momentum``) and standardises by them; in evaluation the running statistics are used
    as they are. The statistics carry no gradient: to the rest of the model this is a fixed
    affine map per token, like batch normalisation in evaluation mode, whatever the batch size.
    Before the first training call it is the identity.
    """

    def __init__(self, num_tokens: int, dim: int, momentum: float = 0.02, eps: float = 1e-5) -> None:
        super().__init__()
        if not 0 < momentum <= 1:
            raise ValueError(f"momentum must lie in (0, 1], got {momentum}")
        self.momentum = float(momentum)
        self.eps = float(eps)
        self.register_buffer("running_mean", torch.zeros(num_tokens, dim))
        self.register_buffer("running_var", torch.ones(num_tokens, dim))
        self.register_buffer("num_batches_tracked", torch.zeros((), dtype=torch.long))

    @torch.no_grad()
    def reset_parameters(self) -> None:
        self.running_mean.zero_()
        self.running_var.fill_(1.0)
        self.num_batches_tracked.zero_()

    @torch.no_grad()
    def _track(self, x: torch.Tensor) -> None:
        mean = x.mean(dim=0)
        var = x.var(dim=0, unbiased=False)
        # A tensor, not a Python number: no device synchronisation on the training step.
        rate = (1.0 / (self.num_batches_tracked + 1).float()).clamp(min=self.momentum)
        shift = mean - self.running_mean
        # The variance of the mixture of the old statistics and the batch's, weighted 1 - rate : rate.
        self.running_var.mul_(1.0 - rate).add_(rate * var + rate * (1.0 - rate) * shift.square())
        self.running_mean.add_(rate * shift)
        self.num_batches_tracked.add_(1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, N, d) -> (B, N, d)
        if self.training:
            self._track(x.detach())
        standardized = (x.float() - self.running_mean.float()) * torch.rsqrt(
            self.running_var.float() + self.eps
        )
        return torch.where(self.num_batches_tracked > 0, standardized, x.float())
