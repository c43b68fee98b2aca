"""The multi-view transformer encoder (MVTE) over concat(prompts, language, observation).

Input tokens are typed (a learned embedding per segment: prompt, language, observation) and
encoded jointly; the output splits back into ``P_hat`` (the prompt positions) and ``X_hat``
(language + observation positions). With no prompts (``n = 0``) it is the plain
transformer-based policy's encoder; task-specific prompts fill the prompt slot, and every
token attends to every other one (one joint encoding).

Example:
    >>> import torch
    >>> from topic_rl.modules.transformer import MultiViewTransformer
    >>> mvte = MultiViewTransformer(width=32, depth=2, heads=4)
    >>> lang, obs = torch.randn(3, 5, 32), torch.randn(3, 4, 32)
    >>> m = torch.ones(3, 5, dtype=torch.bool); k = torch.ones(3, 4, dtype=torch.bool)
    >>> x_hat, x_mask, p_hat = mvte(lang, m, obs, k)
    >>> x_hat.shape, p_hat.shape
    (torch.Size([3, 9, 32]), torch.Size([3, 0, 32]))
"""

from __future__ import annotations

import torch
from torch import nn


class MultiViewTransformer(nn.Module):
    """Pre-norm transformer encoder with segment embeddings and key-padding masks."""

    def __init__(self, width: int, depth: int = 3, heads: int = 4, mlp_ratio: float = 2.0,
                 dropout: float = 0.0):
        super().__init__()
        layer = nn.TransformerEncoderLayer(
            width, heads, int(width * mlp_ratio), dropout, batch_first=True, norm_first=True,
            activation="gelu",
        )
        # nested tensors would skip padded positions only in eval mode: keep one code path
        self.encoder = nn.TransformerEncoder(layer, depth, enable_nested_tensor=False)
        self.segment = nn.Parameter(torch.zeros(3, width))  # prompt, language, observation
        nn.init.normal_(self.segment, std=0.02)
        self.norm = nn.LayerNorm(width)

    def forward(self, lang: torch.Tensor, lang_mask: torch.Tensor, obs: torch.Tensor,
                obs_mask: torch.Tensor, prompts: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Return ``X_hat [*B, m+k, C]``, its mask, and ``P_hat [*B, n, C]``."""
        batch = lang.shape[:-2]
        if prompts is None:
            prompts = lang.new_zeros(*batch, 0, lang.shape[-1])
        n = prompts.shape[-2]
        x = torch.cat([prompts + self.segment[0], lang + self.segment[1], obs + self.segment[2]], -2)
        valid = torch.cat([torch.ones(*batch, n, dtype=torch.bool, device=x.device),
                           lang_mask, obs_mask], -1)
        flat = x.reshape(-1, *x.shape[-2:])
        out = self.norm(self.encoder(flat, src_key_padding_mask=~valid.reshape(-1, valid.shape[-1])))
        out = out.reshape(x.shape)
        return out[..., n:, :], valid[..., n:], out[..., :n, :]
