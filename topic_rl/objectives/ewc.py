"""Elastic weight consolidation: a quadratic penalty weighted by parameter importance.

After each session, :meth:`EWCLoss.consolidate` estimates the diagonal (empirical) Fisher
information of the BC loss, the mean squared gradient over a few batches of that session's
data, adds it to the importance accumulated over earlier sessions ("online" EWC with
``decay``), and moves the anchor to the current parameters. During later training the loss
``loss_ewc = weight / 2 * sum_k F_k (theta_k - theta*_k)^2`` holds the parameters that
mattered for earlier tasks near the anchor. The importance is divided by its mean over all
parameters when ``normalize`` is set, so ``weight`` does not depend on the loss's scale.

Example:
    >>> import torch
    >>> from torch import nn
    >>> from topic_rl.objectives.ewc import EWCLoss
    >>> net = nn.Linear(3, 2)
    >>> ewc = EWCLoss(dict(net.named_parameters()), weight=1.0)
    >>> ewc.consolidate(lambda batch: net(batch).pow(2).mean(), [torch.randn(8, 3)])
    >>> float(ewc()["loss_ewc"].detach())  # zero at the anchor
    0.0
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import torch
from tensordict import TensorDict
from torch import nn
from torchrl.objectives import LossModule


class EWCLoss(LossModule):
    """EWC penalty over ``params`` (name -> parameter); see module docstring."""

    def __init__(self, params: dict[str, nn.Parameter], weight: float = 1.0, decay: float = 1.0,
                 normalize: bool = True):
        super().__init__()
        self.params = dict(params)
        self.weight, self.decay, self.normalize = weight, decay, normalize
        self.fisher: dict[str, torch.Tensor] = {}
        self.anchor: dict[str, torch.Tensor] = {}
        self.sessions = 0

    @property
    def active(self) -> bool:
        return bool(self.anchor)

    def consolidate(self, loss_fn: Callable[[object], torch.Tensor], batches: Iterable) -> None:
        """Add this session's importance (mean squared gradient of ``loss_fn`` per batch)."""
        params = {k: p for k, p in self.params.items() if p.requires_grad}
        sums = {k: torch.zeros_like(p) for k, p in params.items()}
        count = 0
        for batch in batches:
            grads = torch.autograd.grad(loss_fn(batch), list(params.values()), allow_unused=True)
            for (k, _), g in zip(params.items(), grads):
                if g is not None:
                    sums[k] += g.detach() ** 2
            count += 1
        if not count:
            raise ValueError("EWC consolidation needs at least one batch")
        new = {k: v / count for k, v in sums.items()}
        if self.normalize:
            scale = torch.cat([v.flatten() for v in new.values()]).mean().clamp_min(1e-12)
            new = {k: v / scale for k, v in new.items()}
        for k, v in new.items():
            self.fisher[k] = self.decay * self.fisher[k] + v if k in self.fisher else v
        self.anchor = {k: p.detach().clone() for k, p in params.items()}
        self.sessions += 1

    def forward(self, tensordict=None) -> TensorDict:
        device = next(iter(self.params.values())).device
        total = torch.zeros((), device=device)
        for k, anchor in self.anchor.items():
            total = total + (self.fisher[k] * (self.params[k] - anchor) ** 2).sum()
        return TensorDict({"loss_ewc": 0.5 * self.weight * total}, batch_size=[])

    def state_dict(self, *args, **kwargs) -> dict:  # tensors only, no module parameters
        return {"fisher": {k: v.clone() for k, v in self.fisher.items()},
                "anchor": {k: v.clone() for k, v in self.anchor.items()}, "sessions": self.sessions}

    def load_state_dict(self, state: dict, strict: bool = True, assign: bool = False):
        unknown = sorted(set(state["anchor"]) - set(self.params))
        if unknown:
            raise KeyError(f"EWC state names parameters this policy does not have: {unknown[:3]}")
        self.fisher = dict(state["fisher"])
        self.anchor = dict(state["anchor"])
        self.sessions = int(state["sessions"])
