"""Continuous Evolution Strategy (CES): the task relation graph and the policy-weight merge.

Each task is a node: its descriptor (the mean MVTE prompt output ``P_hat`` over its demo
samples, flattened ``n x C``) and its own trained policy weights ``W_i`` (a TensorDict of
the parameters of the strategy's weight scope, the action head's by default). The relation
``s_ij`` between nodes is the cosine similarity of their descriptors
(``relation="similarity"``, the default; ``"distance"`` is 1 - cosine; ``"softmax"`` is a
softmax over the earlier nodes of cosine / ``temperature``). A new task
``j`` gets the merged weights

    W_hat_j = lambda1 * ( (1 / (j - 1)) * sum_{i<j} s_ij W_i + W_j ) + lambda2 * W_base

over every earlier node, base tasks' nodes included (the paper's eq. 3, nodes counted from 1,
so ``j - 1`` is the number of earlier nodes; :meth:`TaskRelationGraph.merged_weights` counts
nodes from 0 and divides by ``j``, the same number). The graph persists in checkpoints (:meth:`state_dict`).

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from topic_rl.continual.ces import TaskRelationGraph, ces_merge
    >>> w = lambda v: TensorDict({"weight": torch.full((2,), float(v))}, [])
    >>> graph = TaskRelationGraph()
    >>> graph.add_node("A", torch.tensor([1.0, 0.0]), w(1))
    0
    >>> graph.add_node("B", torch.tensor([1.0, 1.0]), w(3))
    1
    >>> round(float(graph.relations(1)[0]), 4)  # cos(A, B)
    0.7071
    >>> ces_merge(w(3), [w(1)], torch.tensor([0.5]), w(10), 0.2, 0.8)["weight"]
    tensor([8.7000, 8.7000])
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase

RELATIONS = ("similarity", "distance", "softmax")


def ces_merge(new: TensorDictBase, previous: Sequence[TensorDictBase], relations: torch.Tensor,
              base: TensorDictBase, lambda1: float = 0.2, lambda2: float = 0.8,
              normalize: bool = False) -> TensorDictBase:
    """``lambda1 * (mean_i s_i W_i + W_new) + lambda2 * W_base`` (no earlier node: mean term 0).

    The coefficients sum to ``lambda1 * (1 + mean_i s_i) + lambda2``, above 1 for positive
    relations (the weights are scaled up); ``normalize`` divides by that sum (our option,
    not the paper's).
    """
    if len(previous) != len(relations):
        raise ValueError(f"{len(previous)} earlier weights but {len(relations)} relations")
    task_term = new.clone()
    mean_relation = 0.0
    if previous:
        mixed = sum(float(s) * w for s, w in zip(relations, previous))
        task_term = task_term + mixed / len(previous)
        mean_relation = float(torch.as_tensor(relations).float().mean())
    merged = lambda1 * task_term + lambda2 * base
    if normalize:
        merged = merged / (lambda1 * (1 + mean_relation) + lambda2)
    return merged


class TaskRelationGraph:
    """Nodes (task descriptor, task weights) and their relations (see module docstring)."""

    def __init__(self, relation: str = "similarity", temperature: float = 0.1):
        if relation not in RELATIONS:
            raise ValueError(f"relation must be one of {RELATIONS}, got {relation!r}")
        if not temperature > 0:  # softmax(cos / 0) is inf/nan weights
            raise ValueError(f"temperature (method.options.temperature) must be positive, got {temperature}")
        self.relation, self.temperature = relation, temperature
        self.names: list[str] = []
        self.descriptors: list[torch.Tensor] = []
        self.weights: list[TensorDictBase] = []

    def __len__(self) -> int:
        return len(self.names)

    def add_node(self, name: str, descriptor: torch.Tensor, weights: TensorDictBase) -> int:
        if name in self.names:
            raise ValueError(f"task {name!r} already has a node in the relation graph")
        self.names.append(name)
        self.descriptors.append(descriptor.detach().flatten().clone())
        self.weights.append(weights.detach().clone())
        return len(self.names) - 1

    def similarity_matrix(self) -> torch.Tensor:
        """Cosine similarity between every pair of nodes ``[N, N]`` (the Fig. 6 heatmap)."""
        d = F.normalize(torch.stack(self.descriptors), dim=-1)
        return d @ d.T

    def _relation(self, cos: torch.Tensor) -> torch.Tensor:
        if self.relation == "distance":
            return 1 - cos
        if self.relation == "softmax":
            return torch.softmax(cos / self.temperature, -1)
        return cos

    def relations(self, j: int) -> torch.Tensor:
        """``s_ij`` for every earlier node ``i < j``."""
        if not j:
            return torch.zeros(0)
        return self._relation(self.similarity_matrix()[j, :j])

    def merged_weights(self, j: int, base: TensorDictBase, lambda1: float = 0.2,
                       lambda2: float = 0.8, normalize: bool = False) -> TensorDictBase:
        """``W_hat_j`` of node ``j`` from every earlier node."""
        return ces_merge(self.weights[j], self.weights[:j], self.relations(j), base, lambda1, lambda2,
                         normalize)

    def state_dict(self) -> dict:
        return {"relation": self.relation, "temperature": self.temperature, "names": list(self.names),
                "descriptors": [d.clone() for d in self.descriptors],
                "weights": [w.to_dict() for w in self.weights]}

    def load_state_dict(self, state: dict) -> None:
        self.relation, self.temperature = state["relation"], state["temperature"]
        self.names = list(state["names"])
        self.descriptors = [d.clone() for d in state["descriptors"]]
        self.weights = [TensorDict(w, batch_size=[]) for w in state["weights"]]
