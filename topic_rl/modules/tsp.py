"""Task-Specific Prompts (TSP): per-task prompt tokens, the prompt projection h, and fusion.

- :class:`TaskSpecificPrompts` (a ``TensorDictModule``): task index ``[*B]`` -> ``n`` learnable
  prompts ``[*B, n, C]`` of that task, for the MVTE's prompt slot (prepended to the language
  and observation tokens).
- :class:`PromptFusion` (a ``TensorDictModule``): ``X_out = X_hat + h(P_hat)``, the
  projection ``h`` of the MVTE's prompt outputs (average pooling, linear or MLP over the
  ``n`` prompts) broadcast-added to every output token; with a gate (``gated=True`` on both
  modules, ours), ``X_out = X_hat + g ⊙ h(P_hat)`` with a per-task, per-channel ``g``
  starting at zero, so that a new task's prompts start from the policy without them (with
  the MVTE's ``prompt_attention="read_only"``, exactly).
- :class:`InstructionTaskLookup` (a ``TensorDictModule``): the task index from the
  instruction alone, as the nearest stored instruction embedding (cosine), so a paraphrase
  finds its task's prompts with no task id.
- :func:`add_task_prompts`: the three placed into a policy from
  :func:`~topic_rl.modules.policy.make_policy`, parameters shared with it.

Any TorchRL policy with a prompt slot can take them. Example, on its own:

    >>> import torch
    >>> from tensordict import TensorDict
    >>> from topic_rl.modules.tsp import PromptFusion, TaskSpecificPrompts
    >>> tsp = TaskSpecificPrompts(num_prompts=5, width=32)
    >>> tsp.add_task(), tsp.add_task()
    (0, 1)
    >>> td = TensorDict({"task_index": torch.tensor([1, 0])}, batch_size=[2])
    >>> tsp(td)["prompts"].shape
    torch.Size([2, 5, 32])
    >>> fusion = PromptFusion(width=32, num_prompts=5, projection="avg")
    >>> td["features"] = TensorDict({"x": torch.zeros(2, 9, 32), "prompts": torch.ones(2, 5, 32)}, [2])
    >>> fusion(td)["features", "x"][0, 0, :3]
    tensor([1., 1., 1.])
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn

from topic_rl.modules.prompts import PromptTable

PROJECTIONS = ("avg", "linear", "mlp")


class PromptProjection(nn.Module):
    """h: ``P_hat [*B, n, C]`` -> ``[*B, C]``: average pooling (no parameters), linear or MLP."""

    def __init__(self, kind: str, num_prompts: int, width: int):
        super().__init__()
        if kind not in PROJECTIONS:
            raise ValueError(f"prompt projection must be one of {PROJECTIONS}, got {kind!r}")
        self.kind = kind
        if kind == "linear":
            self.net = nn.Linear(num_prompts * width, width)
        elif kind == "mlp":
            self.net = nn.Sequential(nn.Linear(num_prompts * width, width), nn.GELU(), nn.Linear(width, width))

    def forward(self, p_hat: torch.Tensor) -> torch.Tensor:
        if self.kind == "avg":
            return p_hat.mean(-2)
        return self.net(p_hat.flatten(-2))


class _Fuse(nn.Module):
    def __init__(self, projection: PromptProjection):
        super().__init__()
        self.projection = projection

    def forward(self, x_hat: torch.Tensor, p_hat: torch.Tensor,
                gate: torch.Tensor | None = None) -> torch.Tensor:
        added = self.projection(p_hat).unsqueeze(-2)  # [*B, 1, C]
        return x_hat + (added if gate is None else gate * added)  # gate [*B, 1, C]


class _PromptsAndGate(nn.Module):
    """Two tables read by the same task index: the prompts and their gate."""

    def __init__(self, prompts: PromptTable, gate: PromptTable):
        super().__init__()
        self.prompts, self.gate = prompts, gate

    def forward(self, slot: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.prompts(slot), self.gate(slot)


class TaskSpecificPrompts(TensorDictModule):
    """``n`` learnable prompts per task, read by task index (see module docstring).

    With ``gated=True`` each task also has a gate ``[1, C]`` (written to ``gate_key``,
    initialised to zero) for :class:`PromptFusion` with ``gated=True``.
    """

    def __init__(self, num_prompts: int = 5, width: int = 128, *, task_key="task_index",
                 out_key="prompts", gated: bool = False, gate_key="prompt_gate"):
        table = PromptTable(num_prompts, width)
        if gated:
            module, out_keys = _PromptsAndGate(table, PromptTable(1, width)), [out_key, gate_key]
        else:  # the table itself: checkpoints of ungated prompts keep their parameter names
            module, out_keys = table, [out_key]
        super().__init__(module, in_keys=[task_key], out_keys=out_keys)
        self.gated = gated

    @property
    def table(self) -> PromptTable:
        return self.module.prompts if self.gated else self.module

    def add_task(self, init: torch.Tensor | None = None) -> int:
        """Prompts for a new task (and a zero gate); returns its index."""
        if self.gated:
            self.module.gate.add_slot(torch.zeros(1, self.table.width))
        return self.table.add_slot(init)

    def task_parameters(self, index: int) -> list[nn.Parameter]:
        """What training task ``index`` trains: its prompts (and gate)."""
        out = [self.table.slots[index]]
        if self.gated:
            out.append(self.module.gate.slots[index])
        return out


class PromptFusion(TensorDictModule):
    """``X_out = X_hat + h(P_hat)`` on the MVTE's outputs, or ``X_hat + g ⊙ h(P_hat)`` with
    ``gated=True`` (``g`` read from ``gate_key``; see module docstring)."""

    def __init__(self, width: int, num_prompts: int = 5, projection: str = "avg", *,
                 features_key=("features", "x"), prompts_key=("features", "prompts"),
                 gated: bool = False, gate_key="prompt_gate"):
        in_keys = [features_key, prompts_key] + ([gate_key] if gated else [])
        super().__init__(_Fuse(PromptProjection(projection, num_prompts, width)),
                         in_keys=in_keys, out_keys=[features_key])


class _Lookup(nn.Module):
    def __init__(self, table: torch.Tensor):
        super().__init__()
        self.register_buffer("table", F.normalize(table.float(), dim=-1))  # every instruction
        self.register_buffer("keys", torch.zeros(0, table.shape[-1]))  # known instructions
        self.register_buffer("key_task", torch.zeros(0, dtype=torch.long))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        for name in ("keys", "key_task"):  # grows with the tasks registered
            if prefix + name in state_dict:
                setattr(self, name, torch.empty_like(state_dict[prefix + name]))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def forward(self, instruction: torch.Tensor) -> torch.Tensor:
        if not len(self.keys):
            raise IndexError("InstructionTaskLookup knows no task yet: call register() first")
        query = self.table[instruction.long()]
        return self.key_task[(query @ self.keys.T).argmax(-1)]


class InstructionTaskLookup(TensorDictModule):
    """Task index from the instruction: nearest registered instruction embedding (cosine).

    Args:
        instructions: the suite's instruction table (the ``instruction`` entry indexes it;
            paraphrases included).
        encoder: the frozen text encoder (sentence embeddings, computed once).
    """

    def __init__(self, instructions: Sequence[str], encoder, *, in_key="instruction", out_key="task_index"):
        super().__init__(_Lookup(encoder.encode_sentences(list(instructions))), in_keys=[in_key],
                         out_keys=[out_key])

    def register(self, task: int, instruction_ids: Sequence[int]) -> None:
        """``instruction_ids`` (the training instructions of ``task``) now point to ``task``."""
        lookup = self.module
        ids = torch.as_tensor(list(instruction_ids), dtype=torch.long)
        lookup.keys = torch.cat([lookup.keys, lookup.table[ids]])
        lookup.key_task = torch.cat([lookup.key_task, torch.full((len(ids),), task, dtype=torch.long)])

    def lookup(self, instruction_ids: Sequence[int]) -> list[int]:
        return self.module(torch.as_tensor(list(instruction_ids))).tolist()


def add_task_prompts(policy: TensorDictSequential, lookup: InstructionTaskLookup,
                     prompts: TaskSpecificPrompts, fusion: PromptFusion | None,
                     head: nn.Module | None = None) -> TensorDictSequential:
    """``policy`` with TSP: lookup -> prompts -> MVTE (prompt slot) -> fusion -> ``head``."""
    from topic_rl.modules.policy import with_prompts

    return with_prompts(policy, [lookup, prompts], prompts.out_keys[0], head=head,
                        after=[fusion] if fusion is not None else [])
