"""Task-Specific Prompts (TSP): per-task prompt tokens, the prompt projection h, and fusion.

- :class:`TaskSpecificPrompts` (a ``TensorDictModule``): task index ``[*B]`` -> ``n`` learnable
  prompts ``[*B, n, C]`` of that task, for the MVTE's prompt slot (prepended to the language
  and observation tokens).
- :class:`PromptFusion` (a ``TensorDictModule``): ``X_out = X_hat + h(P_hat)``, the
  projection ``h`` of the MVTE's prompt outputs (average pooling, linear or MLP over the
  ``n`` prompts) broadcast-added to every output token.
- :class:`InstructionTaskLookup` (a ``TensorDictModule``): the task index from the
  instruction and the observation's layout (which state entries it has), as the nearest
  registered instruction embedding (cosine) among the tasks with that layout, so a
  paraphrase finds its task's prompts with no task id.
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
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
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

    def forward(self, x_hat: torch.Tensor, p_hat: torch.Tensor) -> torch.Tensor:
        return x_hat + self.projection(p_hat).unsqueeze(-2)  # [*B, 1, C] onto every token


class TaskSpecificPrompts(TensorDictModule):
    """``n`` learnable prompts per task, read by task index (see module docstring)."""

    def __init__(self, num_prompts: int = 5, width: int = 128, *, task_key="task_index",
                 out_key="prompts"):
        super().__init__(PromptTable(num_prompts, width), in_keys=[task_key], out_keys=[out_key])

    @property
    def table(self) -> PromptTable:
        return self.module

    def add_task(self, init: torch.Tensor | None = None) -> int:
        """Prompts for a new task; returns its index."""
        return self.table.add_slot(init)

    def task_parameters(self, index: int) -> list[nn.Parameter]:
        """What training task ``index`` trains: its prompts."""
        return [self.table.slots[index]]


class PromptFusion(TensorDictModule):
    """``X_out = X_hat + h(P_hat)`` on the MVTE's outputs (see module docstring)."""

    def __init__(self, width: int, num_prompts: int = 5, projection: str = "avg", *,
                 features_key=("features", "x"), prompts_key=("features", "prompts")):
        super().__init__(_Fuse(PromptProjection(projection, num_prompts, width)),
                         in_keys=[features_key, prompts_key], out_keys=[features_key])


def observation_signature(observation: TensorDictBase) -> tuple[str, ...]:
    """Which state entries an observation has (``"extra/goal_pos"``, ...), sorted: the layout
    of a task's observations, the same for every step and seed of the task."""
    return tuple(sorted("/".join(k) for k in observation.keys(True, True)))


def observation_features(observation: TensorDictBase) -> torch.Tensor:
    """The observation's entries flattened and concatenated in sorted key order ``[*B, D]``."""
    batch = observation.batch_size
    return torch.cat([observation.get(k).reshape(*batch, -1).float()
                      for k in sorted(observation.keys(True, True))], -1)


class _Lookup(nn.Module):
    def __init__(self, table: torch.Tensor):
        super().__init__()
        self.register_buffer("table", F.normalize(table.float(), dim=-1))  # every instruction
        self.register_buffer("keys", torch.zeros(0, table.shape[-1]))  # known instructions
        self.register_buffer("key_task", torch.zeros(0, dtype=torch.long))
        self.signatures: dict[int, tuple[str, ...]] = {}  # task -> its observations' entries
        self.scenes: dict[int, dict[str, torch.Tensor]] = {}  # task -> its scene keys

    def get_extra_state(self) -> dict:
        return {"signatures": {int(k): list(v) for k, v in self.signatures.items()},
                "scenes": {int(k): dict(v) for k, v in self.scenes.items()}}

    def set_extra_state(self, state: dict) -> None:
        self.signatures = {int(k): tuple(v) for k, v in state.get("signatures", {}).items()}
        self.scenes = {int(k): dict(v) for k, v in state.get("scenes", {}).items()}

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        for name in ("keys", "key_task"):  # grows with the tasks registered
            if prefix + name in state_dict:
                setattr(self, name, torch.empty_like(state_dict[prefix + name]))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def scene_distance(self, features: torch.Tensor, tasks: list[int]) -> torch.Tensor | None:
        """``[*B, len(tasks)]``: how far the observation's steady entries (those constant within
        an episode, in every one of ``tasks``) lie from each task's scene keys, RMS in units of
        the tasks' largest spread; ``None`` if a task has no keys or no entry is steady."""
        scenes = [self.scenes.get(t) for t in tasks]
        if any(sc is None or sc["centroids"].shape[-1] != features.shape[-1] for sc in scenes):
            return None
        steady = torch.stack([sc["steady"] for sc in scenes]).all(0)
        if not steady.any():
            return None
        scale = torch.stack([sc["spread"] for sc in scenes]).amax(0)[steady].clamp_min(1e-3)
        x = features[..., steady] / scale
        out = []
        for sc in scenes:
            c = sc["centroids"][:, steady] / scale  # [k, S]
            d2 = ((x.unsqueeze(-2) - c) ** 2).mean(-1)  # [*B, k]
            out.append(d2.amin(-1).sqrt())
        return torch.stack(out, -1)

    def scores(self, instruction: torch.Tensor, signature: tuple[str, ...] | None = None,
               observation: TensorDictBase | None = None, scene_weight: float = 0.0
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """Per task: the best cosine of the instruction to its keys ``[*B, T]``, minus
        ``scene_weight`` x the scene distance among tasks of the observation's layout
        (``-inf`` for a task whose registered signature differs), and the task ids ``[T]``."""
        if not len(self.keys):
            raise IndexError("InstructionTaskLookup knows no task yet: call register() first")
        tasks = self.key_task.unique()
        ids = tasks.tolist()
        cos = self.table[instruction.long()] @ self.keys.T  # [*B, keys]
        best = torch.stack([cos[..., self.key_task == t].amax(-1) for t in ids], -1)
        if signature is not None:
            match = torch.tensor([self.signatures.get(t, signature) == signature for t in ids])
            if match.any():  # an observation layout no task was trained on: the instruction alone
                best = best.masked_fill(~match, float("-inf"))
                same = match.nonzero().flatten()
                if len(same) > 1 and observation is not None and scene_weight:  # only then: every policy query asks
                    dist = self.scene_distance(observation_features(observation), [ids[i] for i in same.tolist()])
                    if dist is not None:
                        best[..., same] = best[..., same] - scene_weight * dist
        return best, tasks


class InstructionTaskLookup(TensorDictModuleBase):
    """Task index from the instruction and the observation's layout, with no task id.

    Each task registers the instructions it is trained with (the suite's instruction and its
    paraphrases) and, once its data is seen, the signature of its observations (which state
    entries they have: :func:`observation_signature`) and its scene keys
    (:meth:`register_scene`). A query picks, among the tasks whose signature is the
    observation's, the one with the nearest registered instruction (cosine of frozen
    sentence embeddings) less the scene term; with no such task, among all tasks. The
    instruction alone does not tell PushCube from PullCube ("slide the cube onto the
    target"); their goals lie on opposite sides of the cube (BENCHMARKS.md).

    Args:
        instructions: the suite's instruction table (the ``instruction`` entry indexes it).
        encoder: the frozen text encoder (sentence embeddings, computed once).
        observation_key: where the observation is (``None``: the instruction only).
        margin: a query whose best task beats the second by less than this score is
            reported ambiguous by :meth:`resolve` (``0``: never). The policy still acts with
            the best task: the evaluator counts such picks.
        scene_keys, scene_weight: tasks of one layout are also told apart by their scenes:
            each keeps ``scene_keys`` k-means centroids of its demos' first observations
            (S-Prompts keeps feature centroids likewise), compared on the entries that stay
            constant within an episode (a goal's position: the same all episode long, so
            every query of an episode agrees); ``scene_weight`` x that distance (in spreads)
            is taken off the instruction's cosine (``0``: the instruction alone).

    Example:
        >>> lookup = InstructionTaskLookup(suite.instructions, FrozenTextEncoder())  # doctest: +SKIP
        >>> lookup.register(0, [task.instruction_id, *task.paraphrase_ids], signature)  # doctest: +SKIP
        >>> lookup(td)["task_index"]  # doctest: +SKIP
    """

    def __init__(self, instructions: Sequence[str], encoder, *, in_key="instruction", out_key="task_index",
                 observation_key="observation", margin: float = 0.0, scene_keys: int = 16,
                 scene_weight: float = 0.5):
        super().__init__()
        if margin < 0 or scene_weight < 0 or scene_keys < 1:
            raise ValueError(f"lookup margin and scene_weight must be >= 0 and scene_keys >= 1, got "
                             f"{margin}, {scene_weight}, {scene_keys}")
        self.scene_keys, self.scene_weight = scene_keys, scene_weight
        self.module = _Lookup(encoder.encode_sentences(list(instructions)))
        self.in_key, self.out_key, self.observation_key = in_key, out_key, observation_key
        self.margin = margin
        self.in_keys = [in_key] + ([observation_key] if observation_key is not None else [])
        self.out_keys = [out_key]

    def register(self, task: int, instruction_ids: Sequence[int],
                 signature: Sequence[str] | None = None) -> None:
        """``instruction_ids`` (the training instructions of ``task``) now point to ``task``;
        ``signature``: the entries of its observations (or :meth:`set_signature` later)."""
        lookup = self.module
        ids = torch.as_tensor(list(instruction_ids), dtype=torch.long)
        lookup.keys = torch.cat([lookup.keys, lookup.table[ids]])
        lookup.key_task = torch.cat([lookup.key_task, torch.full((len(ids),), task, dtype=torch.long)])
        if signature is not None:
            self.set_signature(task, signature)

    def set_signature(self, task: int, signature: Sequence[str]) -> None:
        self.module.signatures[int(task)] = tuple(sorted(signature))

    @torch.no_grad()
    def register_scene(self, task: int, observation: TensorDictBase, episode: torch.Tensor) -> None:
        """Scene keys of ``task`` from its training transitions (``observation [N]`` and the
        episode index of each): which entries stay constant within every episode, their
        spread across episodes, and ``scene_keys`` k-means centroids of the episodes' first
        observations (as many as there are episodes, if fewer)."""
        from sklearn.cluster import KMeans

        x = observation_features(observation)
        episode = episode.reshape(-1)
        eps = episode.unique()
        first = torch.stack([x[episode == e][0] for e in eps])
        within = torch.stack([x[episode == e].std(0, unbiased=False) for e in eps]).mean(0)
        spread = first.std(0, unbiased=False) if len(eps) > 1 else torch.zeros_like(first[0])
        steady = within <= 1e-3 + 0.05 * spread  # constant within an episode
        k = min(self.scene_keys, len(eps))
        centroids = first if k == len(eps) else torch.as_tensor(
            KMeans(k, n_init=3, random_state=0).fit(first.numpy()).cluster_centers_, dtype=torch.float32)
        self.module.scenes[int(task)] = {"centroids": centroids.float(), "steady": steady, "spread": spread}

    def resolve(self, instruction: torch.Tensor, signature: Sequence[str] | None = None,
                observation: TensorDictBase | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The picked task ``[*B]``, its margin over the second-best task (``inf`` with one
        candidate) and whether the pick is ambiguous (margin below ``margin``). The
        ``observation`` (if given) supplies the signature and the scene."""
        if observation is not None and signature is None:
            signature = observation_signature(observation)
        best, tasks = self.module.scores(instruction, None if signature is None else tuple(sorted(signature)),
                                         observation, self.scene_weight)
        top = best.topk(min(2, best.shape[-1]), dim=-1)
        picked = tasks[top.indices[..., 0]]
        gap = top.values[..., 0] - top.values[..., 1] if best.shape[-1] > 1 else torch.full_like(
            top.values[..., 0], float("inf"))
        gap = torch.nan_to_num(gap, nan=float("inf"), posinf=float("inf"))  # -inf runner-up: no rival
        return picked, gap, gap < self.margin

    def observation_of(self, td: TensorDictBase) -> TensorDictBase | None:
        if self.observation_key is None:
            return None
        obs = td.get(self.observation_key, None)
        return obs if isinstance(obs, TensorDictBase) else None

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        picked, _, _ = self.resolve(td.get(self.in_key), observation=self.observation_of(td))
        td.set(self.out_key, picked)
        return td

    def lookup(self, instruction_ids: Sequence[int], signature: Sequence[str] | None = None) -> list[int]:
        """The task of each instruction (for an observation with ``signature``, if given)."""
        return self.resolve(torch.as_tensor(list(instruction_ids)), signature)[0].tolist()


def add_task_prompts(policy: TensorDictSequential, lookup: InstructionTaskLookup,
                     prompts: TaskSpecificPrompts, fusion: PromptFusion | None,
                     head: nn.Module | None = None) -> TensorDictSequential:
    """``policy`` with TSP: lookup -> prompts -> MVTE (prompt slot) -> fusion -> ``head``."""
    from topic_rl.modules.policy import with_prompts

    return with_prompts(policy, [lookup, prompts], prompts.out_keys[0], head=head,
                        after=[fusion] if fusion is not None else [])
