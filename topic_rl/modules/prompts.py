"""Learnable prompt tokens, one set of ``n`` per slot (a task, or a session), growable.

:class:`PromptTable` maps an integer slot index ``[*B]`` to prompt tokens ``[*B, n, C]`` for
the MVTE's prompt slot. Each slot is its own ``nn.Parameter``, so a strategy can train one
slot while the optimiser never touches (or weight-decays) the others. :class:`ConstantSlot`
writes a fixed slot index, for training one slot on batches that carry no index.

Example:
    >>> import torch
    >>> from topic_rl.modules.prompts import PromptTable
    >>> table = PromptTable(num_prompts=5, width=32)
    >>> table.add_slot(), table.add_slot()
    (0, 1)
    >>> table(torch.tensor([1, 0, 1])).shape
    torch.Size([3, 5, 32])
"""

from __future__ import annotations

import torch
from torch import nn


class PromptTable(nn.Module):
    """``n`` learnable prompts of width ``C`` per slot (see module docstring)."""

    def __init__(self, num_prompts: int, width: int, init_std: float = 0.02):
        super().__init__()
        if num_prompts < 1:
            raise ValueError(f"num_prompts must be >= 1, got {num_prompts}")
        self.num_prompts, self.width, self.init_std = num_prompts, width, init_std
        self.slots = nn.ParameterList()

    def __len__(self) -> int:
        return len(self.slots)

    def add_slot(self, init: torch.Tensor | None = None) -> int:
        """A new slot (random, or a copy of ``init [n, C]``); returns its index."""
        if init is None:
            init = torch.randn(self.num_prompts, self.width) * self.init_std
        self.slots.append(nn.Parameter(init.detach().clone()))
        return len(self.slots) - 1

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # a checkpoint may hold more slots than this fresh table: grow to its size first
        while f"{prefix}slots.{len(self.slots)}" in state_dict:
            self.add_slot()
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def forward(self, slot: torch.Tensor) -> torch.Tensor:
        if not len(self.slots):
            raise IndexError("this PromptTable has no slots yet: call add_slot() first")
        table = torch.stack(list(self.slots))  # [S, n, C]
        return table[slot.long()]


class ConstantSlot(nn.Module):
    """``slot`` for every element of the batch of ``reference [*B]`` (e.g. ``instruction``)."""

    def __init__(self, slot: int):
        super().__init__()
        self.slot = slot

    def forward(self, reference: torch.Tensor) -> torch.Tensor:
        return torch.full(reference.shape, self.slot, dtype=torch.long, device=reference.device)
