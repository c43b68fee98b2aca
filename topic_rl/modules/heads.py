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


def attention_pool(x: torch.Tensor, mask: torch.Tensor, score: nn.Module) -> torch.Tensor:
    """Softmax-weighted mean of the valid positions, the weights ``score(x)`` learned."""
    logits = score(x).squeeze(-1).masked_fill(~mask, float("-inf"))
    return (torch.softmax(logits, -1).unsqueeze(-1) * x).sum(-2)


class ChunkActionHead(nn.Module):
    """Pool the valid tokens, then an MLP to ``[*B, H, A]`` (deterministic BC head).

    ``pool="mean"`` averages every valid token (language and observation alike);
    ``"attention"`` learns a score per token and takes the softmax-weighted mean.

    The MLP predicts normalised actions; the head returns ``mlp * action_scale +
    action_loc`` in the suite's action space. Both are buffers (identity until
    :meth:`fit_action_normalization`), fixed after the fit: they are not policy weights
    and no strategy trains or merges them.
    """

    def __init__(self, width: int, horizon: int, action_dim: int, hidden: int = 256,
                 pool: str = "mean"):
        super().__init__()
        if pool not in ("mean", "attention"):
            raise ValueError(f"pool must be 'mean' or 'attention', got {pool!r}")
        self.horizon, self.action_dim, self.pool = horizon, action_dim, pool
        self.score = nn.Linear(width, 1) if pool == "attention" else None
        self.mlp = nn.Sequential(
            nn.LayerNorm(width), nn.Linear(width, hidden), nn.GELU(),
            nn.Linear(hidden, horizon * action_dim),
        )
        self.register_buffer("action_loc", torch.zeros(action_dim))
        self.register_buffer("action_scale", torch.ones(action_dim))

    @torch.no_grad()
    def fit_action_normalization(self, actions: torch.Tensor, min_std: float = 1e-2) -> None:
        """Per-dimension mean and std (floored at ``min_std``) of ``actions [N, A]``."""
        actions = actions.reshape(-1, actions.shape[-1]).float()
        if actions.shape[-1] != self.action_dim or len(actions) < 2:
            raise ValueError(f"need at least 2 actions of dimension {self.action_dim}, got {tuple(actions.shape)}")
        self.action_loc.copy_(actions.mean(0))
        self.action_scale.copy_(actions.std(0).clamp_min(min_std))

    def forward(self, features: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        pooled = masked_mean(features, mask) if self.score is None else attention_pool(features, mask, self.score)
        out = self.mlp(pooled)
        return out.reshape(*out.shape[:-1], self.horizon, self.action_dim) * self.action_scale + self.action_loc
