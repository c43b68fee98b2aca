"""Action heads: encoder features -> a chunk of H future actions in the suite's action space.

:class:`ChunkActionHead` is deterministic (an MLP, trained with an elementwise loss);
:class:`DiffusionChunkHead` samples a chunk by denoising (multimodal).

Example:
    >>> import torch
    >>> from topic_rl.modules.heads import ChunkActionHead
    >>> head = ChunkActionHead(width=32, horizon=8, action_dim=7)
    >>> head(torch.randn(4, 9, 32), torch.ones(4, 9, dtype=torch.bool)).shape
    torch.Size([4, 8, 7])
"""

from __future__ import annotations

import math

import torch
from torch import nn


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``x [*B, T, C]`` over the valid positions of ``mask [*B, T]``."""
    weights = mask.unsqueeze(-1).to(x.dtype)
    return (x * weights).sum(-2) / weights.sum(-2).clamp_min(1.0)


class ChunkHead(nn.Module):
    """What every action head shares: token pooling and the action normalisation.

    Pooling averages every valid token (language and observation alike; a learned attention
    pool measured no better and was removed: docs/experiments/2026-12-16-dense-chunks.md).

    Heads predict normalised actions and return ``prediction * action_scale + action_loc``
    in the suite's action space. Both are buffers (identity until
    :meth:`fit_action_normalization`), fixed after the fit: they are not policy weights and
    no strategy trains or merges them.
    """

    def __init__(self, width: int, horizon: int, action_dim: int):
        super().__init__()
        self.horizon, self.action_dim = horizon, action_dim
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

    def pooled(self, features: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """``[*B, C]``: the valid tokens of ``features [*B, T, C]`` pooled."""
        return masked_mean(features, mask)

    def normalize(self, chunk: torch.Tensor) -> torch.Tensor:
        """Suite-space actions ``[..., A]`` -> the head's normalised units."""
        return (chunk - self.action_loc) / self.action_scale

    def denormalize(self, flat: torch.Tensor) -> torch.Tensor:
        """Normalised ``[*B, H * A]`` -> suite-space ``[*B, H, A]``."""
        return flat.reshape(*flat.shape[:-1], self.horizon, self.action_dim) * self.action_scale + self.action_loc


class ChunkActionHead(ChunkHead):
    """Pool the valid tokens, then an MLP to ``[*B, H, A]`` (deterministic BC head; pooling
    and normalisation as in :class:`ChunkHead`)."""

    def __init__(self, width: int, horizon: int, action_dim: int, hidden: int = 256):
        super().__init__(width, horizon, action_dim)
        self.mlp = nn.Sequential(
            nn.LayerNorm(width), nn.Linear(width, hidden), nn.GELU(),
            nn.Linear(hidden, horizon * action_dim),
        )

    def forward(self, features: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        return self.denormalize(self.mlp(self.pooled(features, mask)))


def timestep_embedding(t: torch.Tensor, dim: int, max_period: float = 1000.0) -> torch.Tensor:
    """Sinusoidal embedding ``[..., dim]`` of (float) diffusion timesteps ``t [..., 1]``."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=t.dtype, device=t.device) / half)
    angles = t * freqs
    return torch.cat([angles.cos(), angles.sin()], -1)


class ChunkScoreNetwork(nn.Module):
    """Noise prediction for a flat chunk: a residual MLP over (noisy chunk, condition, t).

    Its input is laid out as torchrl's :class:`~torchrl.modules.DiffusionActor` and
    :class:`~torchrl.objectives.DiffusionBCLoss` build it, ``cat(noisy [D], condition [C],
    t [1])`` with ``t`` the raw step index; the index is embedded sinusoidally here rather
    than fed to a linear layer as a number in the hundreds.
    """

    def __init__(self, action_dim: int, cond_dim: int, hidden: int = 512, blocks: int = 3,
                 time_dim: int = 64):
        super().__init__()
        self.action_dim, self.cond_dim, self.time_dim = action_dim, cond_dim, time_dim
        self.inp = nn.Linear(action_dim + cond_dim + time_dim, hidden)
        self.blocks = nn.ModuleList(
            nn.Sequential(nn.LayerNorm(hidden), nn.Linear(hidden, hidden), nn.GELU(), nn.Linear(hidden, hidden))
            for _ in range(blocks))
        self.out = nn.Sequential(nn.LayerNorm(hidden), nn.Linear(hidden, action_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        noisy, cond, t = x.split([self.action_dim, self.cond_dim, 1], -1)
        h = self.inp(torch.cat([noisy, cond, timestep_embedding(t, self.time_dim)], -1))
        for block in self.blocks:
            h = h + block(h)
        return self.out(h)


class DiffusionChunkHead(ChunkHead):
    """Pool the valid tokens, then denoise a chunk conditioned on them: a multimodal head.

    Trained as DDPM (``train_steps`` noise levels, torchrl's ``DiffusionBCLoss`` on the
    normalised flat chunk: :class:`~topic_rl.continual.trainer.DiffusionChunkLoss`); sampled
    with deterministic DDIM over ``sample_steps`` of those levels, from Gaussian noise (the
    global torch RNG: the evaluator seeds it per run). The linear beta schedule is DDPM's
    1000-step one compressed to ``train_steps`` (``beta`` from ``0.1 / T`` to ``20 / T``, so
    ``T`` must exceed 20), so the last level is pure noise, as sampling assumes.

    Example:
        >>> head = DiffusionChunkHead(width=32, horizon=8, action_dim=7, sample_steps=4)
        >>> head(torch.randn(4, 9, 32), torch.ones(4, 9, dtype=torch.bool)).shape
        torch.Size([4, 8, 7])
    """

    def __init__(self, width: int, horizon: int, action_dim: int, hidden: int = 512,
                 train_steps: int = 100, sample_steps: int = 10,
                 blocks: int = 3, clip_sample: float = 20.0):
        from torchrl.modules import DiffusionActor

        super().__init__(width, horizon, action_dim)
        if train_steps <= 20:
            raise ValueError(f"diffusion train_steps must be more than 20, got {train_steps}: the "
                             "compressed schedule's last beta, 20 / train_steps, must stay under 1")
        if not 1 <= sample_steps <= train_steps:
            raise ValueError(f"diffusion sample_steps must be in [1, train_steps={train_steps}], got {sample_steps}")
        self.sample_steps, self.clip_sample = sample_steps, clip_sample
        flat = horizon * action_dim
        self.cond_norm = nn.LayerNorm(width)
        self.actor = DiffusionActor(flat, score_network=ChunkScoreNetwork(flat, width, hidden, blocks),
                                    num_steps=train_steps, beta_start=0.1 / train_steps,
                                    beta_end=20.0 / train_steps)

    @property
    def ddpm(self) -> nn.Module:
        """torchrl's DDPM module: the schedule, ``add_noise`` and the score network."""
        return self.actor.module

    def condition(self, features: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """``[*B, C]``: what the score network is conditioned on."""
        return self.cond_norm(self.pooled(features, mask))

    def sample(self, cond: torch.Tensor) -> torch.Tensor:
        """Normalised flat chunks ``[*B, H * A]`` by DDIM (eta 0) from Gaussian noise."""
        ddpm = self.ddpm
        alpha_bar = ddpm.alphas_cumprod.to(cond.dtype)
        steps = torch.linspace(ddpm.num_steps - 1, 0, self.sample_steps).round().long().tolist()
        x = torch.randn(*cond.shape[:-1], ddpm.action_dim, dtype=cond.dtype, device=cond.device)
        for i, t in enumerate(steps):
            eps = ddpm.score_network(torch.cat([x, cond, torch.full_like(x[..., :1], t)], -1))
            x0 = (x - (1 - alpha_bar[t]).sqrt() * eps) / alpha_bar[t].sqrt()
            if self.clip_sample:  # early steps can predict far outside the data (std units of the base data: its demos reach 10)
                x0 = x0.clamp(-self.clip_sample, self.clip_sample)
            prev = alpha_bar[steps[i + 1]] if i + 1 < len(steps) else alpha_bar.new_tensor(1.0)
            x = prev.sqrt() * x0 + (1 - prev).sqrt() * eps
        return x

    def forward(self, features: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        return self.denormalize(self.sample(self.condition(features, mask)))


HEADS = ("mlp", "diffusion")
