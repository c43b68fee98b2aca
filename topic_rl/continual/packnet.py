"""PackNet (Mallya and Lazebnik, 2018; a LIBERO baseline): one policy, its weights packed by task.

Every weight matrix element has an owner: the session whose tasks it serves (the base tasks
are session 0's set), or none (free). A session:

1. trains the free elements only (in the base session: all of them), every element an earlier
   session owns held as it is, and everything that is not a weight matrix (biases, norms,
   embeddings) frozen after the base session;
2. prunes, per weight matrix, ``prune_fraction`` of the elements it trained, those of least
   magnitude (PackNet's criterion): they are set to 0 and stay free for later sessions;
3. retrains the elements it kept for ``retrain_steps`` (default a quarter of the session's
   steps), the pruned ones held at 0; the kept ones are then the session's.

A task of session ``s`` acts with the elements owned by sessions ``0..s`` (later sessions'
are masked to 0), so an old task's outputs never change. Its session is found from the
instruction and the observation's layout by TSP's
:class:`~topic_rl.modules.tsp.InstructionTaskLookup` (no task id), and its weights are swapped
in by :class:`~topic_rl.modules.policy.PerTaskWeights`.

The key-pose head's templates are not weights to prune (a template at a small offset is not
an unimportant one): each session trains the template slots seeded for its own tasks' key
poses (all of them in the base session), and a task acts with the templates as its session
left them.

Held elements stay bit for bit: their gradients are masked to 0 and the session's AdamW runs
without weight decay (Adam moves no element whose gradient was always 0).

Example:
    >>> from topic_rl.continual import make_strategy  # doctest: +SKIP
    >>> strategy = make_strategy("packnet", policy, encoder, prune_fraction=0.5)  # doctest: +SKIP
"""

from __future__ import annotations

from dataclasses import replace

import torch
from tensordict import TensorDict
from torch import nn

from topic_rl.continual.base import Strategy, require_positive
from topic_rl.continual.trainer import BCTrainer
from topic_rl.modules.keypose_head import KEYPOSE_TEMPLATE_PARAMS
from topic_rl.modules.policy import PerTaskWeights, action_head, instructions_of, template_state
from topic_rl.modules.tsp import InstructionTaskLookup, observation_signature

TASK_KEY = "task_index"
FREE = -1  # the owner of an element no session keeps


def prunable_names(policy: nn.Module) -> list[str]:
    """The policy's weight matrices (linear layers' and attention projections'), the
    elements PackNet packs; the key-pose templates are not among them."""
    return [n for n, p in policy.named_parameters()
            if p.dim() == 2 and n.endswith("weight") and n.rsplit(".", 1)[-1] not in KEYPOSE_TEMPLATE_PARAMS]


class PackNet(Strategy):
    """PackNet's iterative pruning over FSAIL sessions (see module docstring).

    Args:
        prune_fraction: share of the elements a session trained that it frees again.
        retrain_steps: BC steps after pruning (``None``: a quarter of the session's steps).
        lr: the incremental sessions' learning rate (``None``: the session's); the free
            elements start at 0.
        lookup_margin: as TSP's (picks closer than this are counted ambiguous; 0: off).
    """

    name = "packnet"
    shares_base_eval = False  # session 0 ends pruned and retrained: not the plain base policy

    def __init__(self, policy, encoder, *, prune_fraction: float = 0.5, retrain_steps: int | None = None,
                 lr: float | None = None, lookup_margin: float = 0.0, **kwargs):
        super().__init__(policy, encoder, **kwargs)
        require_positive(lr=lr)
        if lr is not None:
            self.session_cfg = replace(self.session_cfg, lr=float(lr))
        if not 0 < prune_fraction < 1:
            raise ValueError(f"method.options.prune_fraction must be in (0, 1), got {prune_fraction}")
        require_positive(retrain_steps=retrain_steps)
        self.prune_fraction, self.retrain_steps = float(prune_fraction), retrain_steps
        self.names = prunable_names(policy)
        params = dict(policy.named_parameters())
        self.owner = {n: torch.full(params[n].shape, FREE, dtype=torch.int16) for n in self.names}
        head_params = {f"module.{len(policy.module) - 1}.module.{n}" for n in KEYPOSE_TEMPLATE_PARAMS}
        self.template_names = sorted(n for n in params if n in head_params)
        self.lookup = InstructionTaskLookup(instructions_of(policy), encoder, out_key=TASK_KEY, margin=lookup_margin)
        self.slots: dict[str, int] = {}
        self.slot_session: list[int] = []  # per lookup slot: the session of its task
        self.templates: list[TensorDict] = []  # per session: the templates it ended with
        self._rows: torch.Tensor | None = None  # the template slots this session trains
        self.sessions_done = 0

    # ------------------------------------------------------------------ masks
    def masks(self, session: int) -> dict[str, torch.Tensor]:
        """Per weight matrix: the elements a task of ``session`` acts with."""
        return {n: (o != FREE) & (o <= session) for n, o in self.owner.items()}

    def _trainable(self, index: int, owned_now: bool) -> dict[str, torch.Tensor]:
        """Per weight matrix, the elements this session trains: the free ones (training) or
        the ones it owns (retraining after pruning)."""
        return {n: (o == index) if owned_now else (o == FREE) for n, o in self.owner.items()}

    def _train(self, session, steps: int, owned_now: bool, checkpoint=None, log: str = "train") -> dict:
        masks = self._trainable(session.index, owned_now)
        params = dict(self.policy.named_parameters())
        train, handles = [], []
        for name in self.names:
            p = params[name].requires_grad_(True)
            mask = masks[name].to(p.dtype)
            handles.append(p.register_hook(lambda g, m=mask: g * m))
            train.append(p)
        for name in self.template_names:
            p = params[name].requires_grad_(True)
            if self._rows is not None:  # a later session: only its own tasks' template slots
                rows = self._rows.to(p.dtype).reshape(-1, *([1] * (p.dim() - 1)))
                handles.append(p.register_hook(lambda g, m=rows: g * m))
            train.append(p)
        cfg = self.base_cfg if session.index == 0 else self.session_cfg
        # no weight decay: it would move the held elements (Adam leaves zero-gradient ones alone)
        cfg = replace(cfg, steps=steps, weight_decay=0.0)
        try:
            trainer = BCTrainer(self.policy, cfg, params=train, logger=self.logger, checkpoint=checkpoint,
                                log_prefix=f"session{session.index}/{log}", log_step_offset=self.trained_steps)
            stats = trainer.fit(session.partition)
            self.trained_steps += trainer.step
        finally:
            for h in handles:
                h.remove()
            for p in self.policy.parameters():
                p.requires_grad_(False)
        return stats

    @torch.no_grad()
    def _prune(self, index: int) -> None:
        """Free ``prune_fraction`` of the elements this session trained, those of least
        magnitude in each weight matrix; the rest become the session's."""
        params = dict(self.policy.named_parameters())
        for name in self.names:
            trained = self.owner[name] == FREE
            where = trained.flatten().nonzero().flatten()
            values = params[name].flatten()[where].abs()
            keep = values.numel() - int(round(self.prune_fraction * values.numel()))
            if keep <= 0:
                continue
            # exactly `keep` elements (ties broken by topk's order: untrained zeros are many)
            kept = torch.zeros_like(trained).flatten()
            kept[where[values.topk(keep).indices]] = True
            kept = kept.reshape(trained.shape)
            self.owner[name][kept] = index
            params[name][trained & ~kept] = 0.0

    # ------------------------------------------------------------------ session hooks
    def begin_session(self, session) -> None:
        head = action_head(self.policy)
        used = getattr(head, "template_used", None)
        before = None if used is None else used.clone()
        super().begin_session(session)
        self._rows = None if (before is None or session.index == 0) else (used & ~before)

    def fit(self, session, checkpoint=None) -> dict:
        if session.index == 0:  # the base session every method shares (loaded when stored)
            return super().fit(session, checkpoint)
        steps = self.session_cfg.steps
        return self._train(session, steps, owned_now=False)

    def end_session(self, session) -> None:
        for p in self.policy.parameters():
            p.requires_grad_(False)
        self._prune(session.index)
        cfg = self.base_cfg if session.index == 0 else self.session_cfg
        steps = self.retrain_steps or max(1, cfg.steps // 4)
        self._train(session, steps, owned_now=True, log="retrain")
        self.templates.append(template_state(self.policy))
        for task in session.new_tasks:
            seen = session.partition.task_buffer(task.name)[:]
            slot = len(self.slots)
            self.lookup.register(slot, [task.instruction_id, *task.paraphrase_ids])
            self.lookup.set_signature(slot, observation_signature(seen["observation"]))
            self.lookup.register_scene(slot, seen["observation"], seen["episode"])
            self.slots[task.name] = slot
            self.slot_session.append(session.index)
        self.sessions_done = session.index + 1
        self.policy.eval()

    def session_weights(self, session: int) -> TensorDict:
        """What a task of ``session`` acts with: the weight matrices masked to sessions
        ``0..session``, and that session's templates."""
        params = dict(self.policy.named_parameters())
        masks = self.masks(session)
        out = TensorDict({n: params[n].detach() * masks[n].to(params[n].dtype) for n in self.names}, [])
        out = out.update(self.templates[session].flatten_keys("."))
        return out.unflatten_keys(".")

    def eval_policy(self) -> nn.Module:
        per_session = [self.session_weights(s) for s in range(self.sessions_done)]
        return PerTaskWeights(self.policy, self.policy, [per_session[s] for s in self.slot_session],
                              task_module=self.lookup, task_key=TASK_KEY).eval()

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict:
        return {**super().state_dict(), "owner": {n: o.clone() for n, o in self.owner.items()},
                "lookup": self.lookup.state_dict(), "slots": dict(self.slots),
                "slot_session": list(self.slot_session), "templates": [t.to_dict() for t in self.templates],
                "sessions_done": self.sessions_done}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self.owner = {n: o.clone() for n, o in state["owner"].items()}
        self.lookup.load_state_dict(state["lookup"])
        self.slots = dict(state["slots"])
        self.slot_session = list(state["slot_session"])
        self.templates = [TensorDict(t, []) for t in state["templates"]]
        self.sessions_done = int(state["sessions_done"])
        for p in self.policy.parameters():
            p.requires_grad_(False)

    @torch.no_grad()
    def identify(self, td) -> list[tuple[str, bool]]:
        names = {slot: name for name, slot in self.slots.items()}
        picked, _, ambiguous = self.lookup.resolve(td.get("instruction"), observation=self.lookup.observation_of(td))
        return [(names[int(p)], bool(a)) for p, a in zip(picked.reshape(-1), ambiguous.reshape(-1))]

    def extras(self) -> dict:
        """Elements each session keeps, and those still free."""
        owned = torch.cat([o.flatten() for o in self.owner.values()]) if self.owner else torch.zeros(0)
        kept = {str(s): int((owned == s).sum()) for s in range(self.sessions_done)}
        return {"packnet_elements": {**kept, "free": int((owned == FREE).sum())}} if self.sessions_done else {}

    def describe(self) -> dict:
        out = {**super().describe(), "prune_fraction": self.prune_fraction, "retrain_steps": self.retrain_steps,
               "lr": self.session_cfg.lr,
               "weight_matrices": len(self.names)}
        if self.lookup.margin:
            out["lookup_margin"] = self.lookup.margin
        return out


__all__ = ["FREE", "PackNet", "prunable_names"]
