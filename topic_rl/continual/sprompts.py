"""S-Prompts: per-session prompts and head on a frozen backbone, picked by nearest key.

Session 0 is the base policy itself (its backbone and head, no prompts). Every later
session trains its own ``n`` prompt tokens and a copy of the action head, the backbone
frozen, on that session's data alone. Its keys are the k-means centroids of the frozen
features (the base policy's mean-pooled MVTE output, no prompts) of its training samples;
session 0's keys come from the base data. At test time each sample's features pick the
nearest key, and that key's session supplies the prompts and head: no task id is given,
only the instruction and the observation.
"""

from __future__ import annotations

import copy

import torch
from sklearn.cluster import KMeans
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn

from topic_rl.continual.base import Strategy, require_positive
from topic_rl.modules.heads import masked_mean
from topic_rl.modules.policy import ACTION_KEY, policy_width, with_prompts
from topic_rl.modules.prompts import ConstantSlot, PromptTable

SLOT_KEY = "prompt_slot"
PROMPT_KEY = "prompts"


class SPromptsPolicy(nn.Module):
    """The evaluation policy: key lookup, then the chosen session's prompts and head."""

    def __init__(self, base: TensorDictSequential, prompts: PromptTable, heads: nn.ModuleList,
                 keys: torch.Tensor, key_session: torch.Tensor):
        super().__init__()
        self.base, self.prompts, self.heads = base, prompts, heads
        self.keys, self.key_session = keys, key_session
        self._backbone = TensorDictSequential(*list(base.module)[:-1])
        self._prompted: dict[int, TensorDictSequential] = {}  # built once per slot (eval hot path)

    def features(self, td: TensorDictBase) -> torch.Tensor:
        """Frozen features ``[*B, C]``: the base backbone's pooled output, no prompts."""
        out = self._backbone(td.clone(False))
        return masked_mean(out["features", "x"], out["features", "mask"])

    def select(self, td: TensorDictBase) -> torch.Tensor:
        """Session index ``[*B]`` of each sample's nearest key."""
        dist = torch.cdist(self.features(td).reshape(-1, self.keys.shape[-1]), self.keys)
        return self.key_session[dist.argmin(-1)].reshape(td.batch_size)

    def prompted(self, slot: int) -> TensorDictSequential:
        """The base policy with session ``slot + 1``'s prompts and head."""
        if slot not in self._prompted:
            self._prompted[slot] = self._build_prompted(slot)
        return self._prompted[slot]

    def _build_prompted(self, slot: int) -> TensorDictSequential:
        return with_prompts(self.base, [
            TensorDictModule(ConstantSlot(slot), in_keys=["instruction"], out_keys=[SLOT_KEY]),
            TensorDictModule(self.prompts, in_keys=[SLOT_KEY], out_keys=[PROMPT_KEY]),
        ], PROMPT_KEY, head=self.heads[slot])

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        session = self.select(td)
        action = None
        for s in session.unique().tolist():
            mask = session == s
            sub = td[mask].clone(False)
            module = self.base if s == 0 else self.prompted(s - 1)
            chunk = module(sub)[ACTION_KEY]
            if action is None:
                action = chunk.new_zeros(*td.batch_size, *chunk.shape[td.batch_dims:])
            action[mask] = chunk
        td.set(ACTION_KEY, action)
        td.set("selected_session", session)
        return td


class SPrompts(Strategy):
    """S-Prompts (see module docstring).

    Args:
        num_prompts: prompt tokens per session.
        keys_per_session: k of the k-means keys of each session.
        key_samples: training samples the keys are computed from.
    """

    name = "sprompts"

    def __init__(self, policy, encoder, *, num_prompts: int = 5, keys_per_session: int = 5,
                 key_samples: int = 1024, **kwargs):
        super().__init__(policy, encoder, **kwargs)
        require_positive(num_prompts=num_prompts, keys_per_session=keys_per_session, key_samples=key_samples)
        self.num_prompts, self.keys_per_session, self.key_samples = num_prompts, keys_per_session, key_samples
        width = policy_width(policy)
        self.prompts = PromptTable(num_prompts, width)
        self.heads = nn.ModuleList()
        self.keys = torch.zeros(0, width)
        self.key_session = torch.zeros(0, dtype=torch.long)

    def _eval_module(self) -> SPromptsPolicy:
        return SPromptsPolicy(self.policy, self.prompts, self.heads, self.keys, self.key_session)

    def begin_session(self, session) -> None:
        super().begin_session(session)
        if session.index > 0:
            # the backbone and base head stay as session 0 left them
            for p in self.policy.parameters():
                p.requires_grad_(False)
            self.prompts.add_slot()
            self.heads.append(copy.deepcopy(self.policy.module[-1]).requires_grad_(True))

    def train_module(self, session):
        if session.index == 0:
            return self.policy
        return self._eval_module().prompted(session.index - 1)

    def trainable(self, session):
        if session.index == 0:
            return [p for p in self.policy.parameters() if p.requires_grad]
        return [self.prompts.slots[session.index - 1], *self.heads[session.index - 1].parameters()]

    @torch.no_grad()
    def end_session(self, session) -> None:
        self.policy.eval()
        batch = session.partition.sample(max(self.key_samples, len(session.partition.task_names)))
        feats = torch.cat([self._eval_module().features(td) for td in batch.tensordicts])
        k = min(self.keys_per_session, len(feats))
        centroids = KMeans(n_clusters=k, n_init=4, random_state=0).fit(feats.double().numpy()).cluster_centers_
        self.keys = torch.cat([self.keys, torch.as_tensor(centroids, dtype=self.keys.dtype)])
        self.key_session = torch.cat([self.key_session, torch.full((k,), session.index, dtype=torch.long)])

    def eval_policy(self) -> nn.Module:
        return self._eval_module()

    def state_dict(self) -> dict:
        return {**super().state_dict(), "prompts": self.prompts.state_dict(),
                "heads": [h.state_dict() for h in self.heads], "keys": self.keys,
                "key_session": self.key_session}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self.prompts.load_state_dict(state["prompts"])
        self.heads = nn.ModuleList()
        for head_state in state["heads"]:
            head = copy.deepcopy(self.policy.module[-1])
            head.load_state_dict(head_state)
            self.heads.append(head)
        self.keys, self.key_session = state["keys"], state["key_session"]
        if self.heads:  # past session 0: the backbone is frozen
            for p in self.policy.parameters():
                p.requires_grad_(False)

    def describe(self) -> dict:
        return {**super().describe(), "num_prompts": self.num_prompts,
                "keys_per_session": self.keys_per_session}
