"""Action heads: encoder features -> a chunk of H future actions in the suite's action space.

Example:
    >>> import torch
    >>> from topic_rl.modules.heads import ChunkActionHead
    >>> head = ChunkActionHead(width=32, horizon=8, action_dim=7)
    >>> head(torch.randn(4, 9, 32), torch.ones(4, 9, dtype=torch.bool)).shape
    torch.Size([4, 8, 7])
"""

from __future__ import annotations

import torch
from torch import nn


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``x [*B, T, C]`` over the valid positions of ``mask [*B, T]``."""
    weights = mask.unsqueeze(-1).to(x.dtype)
    return (x * weights).sum(-2) / weights.sum(-2).clamp_min(1.0)


class ChunkActionHead(nn.Module):
    """Mean-pool the valid tokens, then an MLP to ``[*B, H, A]`` (deterministic BC head)."""

    def __init__(self, width: int, horizon: int, action_dim: int, hidden: int = 256):
        super().__init__()
        self.horizon, self.action_dim = horizon, action_dim
        self.mlp = nn.Sequential(
            nn.LayerNorm(width), nn.Linear(width, hidden), nn.GELU(),
            nn.Linear(hidden, horizon * action_dim),
        )

    def forward(self, features: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        out = self.mlp(masked_mean(features, mask))
        return out.reshape(*out.shape[:-1], self.horizon, self.action_dim)
