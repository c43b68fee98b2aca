"""TOPIC (TSP + CES) and its ablation TSP (no CES), through the common strategy interface.

Training follows the paper's three stages (SPEC.md 4):

1. base session, multi-task: the backbone R and ``W_base`` (the plain base policy, shared
   with every other method);
2. still in session 0, per base task ``i``, R frozen: that task's prompts ``P_i`` and head
   ``W_i`` (from ``W_base``) on its own demos; its node (descriptor, ``W_i``) joins the task
   relation graph. A learnable projection h (linear/MLP) is trained here and then frozen;
3. each incremental session, R frozen: the new task's prompts and head on its few shots,
   then its node.

Which head acts (our reading of the paper, whose eq. 4 uses one updated policy for every
task): every seen task uses one head with its own prompts. After session 0 that head is
``W_base`` (the stage-2 heads ``W_i`` are the graph's nodes: serving them instead measured
worse, PullCube 0.6 against 1.0 on mini at two of three seeds, BENCHMARKS.md); after session
``j >= 1``, ``topic`` makes it the CES merge ``W_hat_j`` and starts the next task's head from
it; ``tsp`` (the ablation) uses the newest trained ``W_j`` and fine-tunes it onward. The task, and so its prompts, is found from the
instruction (its suite wordings registered) and the observation's layout
(:class:`~topic_rl.modules.tsp.InstructionTaskLookup`).

``task_heads=True`` (ours, not the paper's eq. 4) keeps instead the head each task was served
at the end of the session it was learned in: ``W_base`` for a base task (as above; until
2026-12-25 its stage-2 ``W_i``, which served fsail15's base tasks worse: 0.68 against 0.76
after session 0: docs/experiments/2026-12-25-topic-new-tasks.md), the merge ``W_hat_j`` (``topic``) or ``W_j`` (``tsp``) for an
incremental one. The instruction lookup that picks a task's prompts picks its
head too, so with R frozen a seen task's policy never changes after its session.

"Head" above is W of ``weight_scope`` (SPEC 3): ``"head"`` (default), ``"head+last_block"``
(also the MVTE's last block) or ``"all"`` (every policy parameter; R is then empty). Every
task's W is trained, stored and merged at that scope; the policy itself keeps R and
``W_base``, and the weights are swapped in per task at evaluation
(:class:`~topic_rl.modules.policy.PerTaskWeights`).

Own templates (``own_templates=True``, the default; ours: the paper's head has no per-task
rows). The key-pose head's templates seeded in an incremental session (free slots, from its
new task's demos) are that task's own, as its prompts are, not a part of the shared W:

- the CES merge leaves them out: ``W_hat_j`` takes them from ``W_j``; the merge mixes
  the shared weights and the base session's templates only. (Merged, a new template's
  choice logits are a fifth of the trained ones plus ``W_base``'s untrained rows: the merge
  was ``W_base`` for the new task, BENCHMARKS.md, "Why the merge erases the new task".)
- ``topic`` then fits the new task's prompts and own templates (their offsets, frames,
  grippers and choice logits) to the merged head on its shots (``refit_steps`` at
  ``refit_lr``), every other parameter frozen at the merge;
- later sessions (merges, ``tsp``'s fine-tuning) leave them as their session ended;
- a task never chooses a template seeded after its session (``template_used`` is swapped
  per task, as PackNet does), so no other task acts differently because of them.

"""

from __future__ import annotations

from dataclasses import replace

import torch
from tensordict import TensorDict
from torch import nn

from topic_rl.continual.base import Strategy, require_positive
from topic_rl.continual.ces import TaskRelationGraph
from topic_rl.continual.trainer import BCTrainer
from topic_rl.data.buffers import SessionPartition
from topic_rl.modules.keypose_head import KEYPOSE_TEMPLATE_PARAMS, template_rows
from topic_rl.modules.policy import (
    PerTaskWeights,
    action_head,
    assign_weights,
    instructions_of,
    policy_weight_names,
    policy_width,
    weights_of,
)
from topic_rl.modules.tsp import (
    InstructionTaskLookup,
    PromptFusion,
    TaskSpecificPrompts,
    add_task_prompts,
    observation_signature,
)

TASK_KEY = "task_index"
TASK_HEADS = (False, True)
# options measured no gain and removed: option -> (the value that meant today's behaviour, why).
# A run folder's config from before names the old value and still loads; any other is refused.
_GATED = ("gated read-only prompts measured below full attention with key poses (mini 90.3 / 79.7 "
          "against 92.7 / 83.7 at 5 / 1 shots: docs/experiments/2026-12-24-refit-steps.md); leave it out")
_BASE_PROMPTS = ("the base tasks' prompts trained in stage 1 measured no gain with key poses (mini 98.7 / 89.7 "
                 "against 98.7 / 86.7 at 5 / 1 shots) and cost a base session of its own: "
                 "docs/experiments/2026-12-24-weight-scope.md; leave it out")
REMOVED_OPTIONS = {"prompt_attention": ("full", _GATED), "prompt_gate": (False, _GATED),
                   "base_prompts": (False, _BASE_PROMPTS)}


class TSP(Strategy):
    """Task-specific prompts without CES (see module docstring).

    Args:
        num_prompts: n, prompts per task.
        projection: h, ``"avg"`` | ``"linear"`` | ``"mlp"``.
        stage2_steps: BC steps per base task in stage 2 (default: the session settings').
        descriptor_samples: samples the node descriptor is averaged over.
        lambda1, lambda2, relation, temperature, ces_normalize: CES settings (``topic`` only).
        task_heads: keep one head per seen task instead of one shared head (module docstring).
        weight_scope: which parameters are a task's W: ``"head"`` | ``"head+last_block"`` |
            ``"all"`` (module docstring).
        lookup_margin: the task lookup's margin rule (picks closer than this are counted as
            ambiguous in ``results.json``; 0: off).
        own_templates: key-pose templates seeded in an incremental session are its task's own
            (module docstring, "Own templates").
        refit_steps, refit_lr: ``topic`` with ``own_templates``: BC steps and lr that fit the
            new task's prompts and own templates to the merged head (default: the session's
            steps, lr 1e-3; 0 steps: no refit).
    """

    name = "tsp"
    use_ces = False
    shares_base_eval = False  # session 0 ends with stage 2: its policy is not the plain base one

    def __init__(self, policy, encoder, *, num_prompts: int = 5, projection: str = "avg",
                 stage2_steps: int | None = None, descriptor_samples: int = 512,
                 lambda1: float = 0.2, lambda2: float = 0.8, relation: str = "similarity",
                 temperature: float = 0.1, ces_normalize: bool = False, task_heads: bool = False,
                 weight_scope: str = "head",
                 lookup_margin: float = 0.0, own_templates: bool = True, refit_steps: int | None = None,
                 refit_lr: float = 1e-3, **kwargs):
        for option in sorted(REMOVED_OPTIONS.keys() & kwargs.keys()):
            same, why = REMOVED_OPTIONS[option]
            if kwargs.pop(option) != same:
                raise ValueError(f"method.options.{option} was removed: {why}")
        super().__init__(policy, encoder, **kwargs)
        require_positive(num_prompts=num_prompts, stage2_steps=stage2_steps, descriptor_samples=descriptor_samples)
        width = policy_width(policy)
        self.num_prompts, self.projection = num_prompts, projection
        self.prompts = TaskSpecificPrompts(num_prompts, width, task_key=TASK_KEY)
        self.fusion = PromptFusion(width, num_prompts, projection)
        self.lookup = InstructionTaskLookup(instructions_of(policy), encoder, out_key=TASK_KEY, margin=lookup_margin)
        self.graph = TaskRelationGraph(relation, temperature)
        self.lambda1, self.lambda2, self.ces_normalize = lambda1, lambda2, ces_normalize
        self.stage2_cfg = replace(self.session_cfg, steps=stage2_steps) if stage2_steps else self.session_cfg
        self.descriptor_samples = descriptor_samples
        self.slots: dict[str, int] = {}
        self.w_base: TensorDict | None = None
        self.current: TensorDict | None = None  # the head every seen task uses (session >= 1)
        if task_heads == "incremental":  # removed 2026-12-24: no gain on mini or fsail15
            raise ValueError("method.options.task_heads=incremental was removed on 2026-12-24 after it "
                             "measured no gain (docs/experiments/2026-12-24-gripper-weight.md); "
                             "use false or true")
        if task_heads not in TASK_HEADS:
            raise ValueError(f"method.options.task_heads must be one of {TASK_HEADS}, got {task_heads!r}")
        self.task_heads = task_heads
        self.weight_scope = weight_scope
        self.weight_names = policy_weight_names(policy, weight_scope)
        self.slot_weights: list[TensorDict] = []  # per prompt slot: the W the task ended its session with
        self.sessions_done = 0
        if refit_steps is not None and refit_steps < 0:
            raise ValueError(f"method.options.refit_steps must be 0 or more, got {refit_steps}")
        require_positive(refit_lr=refit_lr)
        self.own_templates = own_templates
        self.refit_cfg = replace(self.session_cfg, lr=refit_lr,
                                 steps=self.session_cfg.steps if refit_steps is None else refit_steps)
        self.template_session: torch.Tensor | None = None  # [P]: the session that seeded each template (-1: none)
        self.slot_templates: list[torch.Tensor] = []  # per prompt slot: the templates seeded by its session's end

    # ------------------------------------------------------------------ weights
    def _task_policy(self):
        """The policy with TSP (its parameters shared with ``self.policy``)."""
        return add_task_prompts(self.policy, self.lookup, self.prompts, self.fusion)

    def _weight_params(self) -> list[nn.Parameter]:
        return [self.policy.get_parameter(n) for n in self.weight_names]

    def policy_with(self, weights) -> PerTaskWeights:
        """The TSP policy acting with ``weights``: one W for every task, or a list, one per
        prompt slot."""
        return PerTaskWeights(self._task_policy(), self.policy, weights, task_module=self.lookup,
                              task_key=TASK_KEY).eval()

    def _new_task(self, task) -> int:
        slot = self.prompts.add_task()
        # every wording the suite gives the task; its observations' layout once its data is seen
        self.lookup.register(slot, [task.instruction_id, *task.paraphrase_ids])
        self.slots[task.name] = slot
        return slot

    @torch.no_grad()
    def _descriptor(self, module, source) -> torch.Tensor:
        batch = source.sample(max(self.descriptor_samples, len(source.task_names)))
        out = torch.cat([module(td.clone(False))["features", "prompts"].flatten(-2) for td in batch.tensordicts])
        return out.mean(0)

    def _train_task(self, task, slot, source, cfg, init: TensorDict, train_fusion: bool, session: int) -> None:
        """Train one task's prompts (slot ``slot``) and W (R frozen) from ``init``, then add its
        node. The policy's own W goes back to ``W_base`` afterwards."""
        seen = source.task_buffer(task.name)[:]  # its layout and scene keys, for the task lookup
        self.lookup.set_signature(slot, observation_signature(seen["observation"]))
        self.lookup.register_scene(slot, seen["observation"], seen["episode"])
        assign_weights(self.policy, init)
        weights = [p.requires_grad_(True) for p in self._weight_params()]
        module = self._task_policy()
        params = [*self.prompts.task_parameters(slot), *weights]
        if train_fusion:
            params += list(self.fusion.parameters())
        trainer = BCTrainer(module, cfg, params=params, logger=self.logger,
                            log_prefix=f"session{session}/{task.name}/train", log_step_offset=self.trained_steps)
        trainer.fit(source)
        self.trained_steps += trainer.step
        self._freeze_backbone()
        module.eval()
        self.graph.add_node(task.name, self._descriptor(module, source),
                            weights_of(self.policy, self.weight_names))
        assign_weights(self.policy, self.w_base)

    # ------------------------------------------------------------------ session hooks
    def begin_session(self, session) -> None:
        head = action_head(self.policy)
        templates = getattr(head, "template_used", None)
        before = None if templates is None else templates.clone()
        super().begin_session(session)
        if before is not None and session.index > 0:
            self._share_new_templates(head, templates & ~before)

    @torch.no_grad()
    def _share_new_templates(self, head, slots: torch.Tensor) -> None:
        """Key-pose templates seeded for this session's tasks (in free slots, which no earlier
        task uses) go into every stored W: the new task's training starts from the current
        head, and the merge mixes ``W_base`` and the graph's heads, which would otherwise hold
        those slots' unseeded values."""
        if not slots.any():
            return
        own = dict(self.policy.named_parameters())
        names = [n for n in self.weight_names if n.rsplit(".", 1)[-1] in KEYPOSE_TEMPLATE_PARAMS]
        stored = [self.w_base, self.current, *self.graph.weights, *self.slot_weights]
        for weights in stored:
            if weights is None:
                continue
            flat = weights.flatten_keys(".")
            for name in names:
                flat[name][slots] = own[name][slots]
            weights.update(flat.unflatten_keys("."))

    def fit(self, session, checkpoint=None) -> dict:
        if session.index == 0:
            return super().fit(session, checkpoint)  # stage 1: the plain base policy
        self._freeze_backbone()
        part = session.partition
        for task in session.new_tasks:  # stage 3, each new task on its own shots
            view = SessionPartition(session.index, {task.name: part.task_buffer(task.name)}, part.generator)
            slot = self._new_task(task)
            self._train_task(task, slot, view, self.session_cfg, self.current, False, session.index)
        return {}

    def end_session(self, session) -> None:
        used = getattr(action_head(self.policy), "template_used", None)
        if used is not None:
            if self.template_session is None:
                self.template_session = torch.full(used.shape, -1, dtype=torch.long)
            self.template_session[used & (self.template_session < 0)] = session.index
        if session.index == 0:  # stage 2, on every base task
            self.w_base = weights_of(self.policy, self.weight_names)
            self._freeze_backbone()
            part = session.partition
            for task in session.new_tasks:
                view = SessionPartition(0, {task.name: part.task_buffer(task.name)}, part.generator)
                slot = self._new_task(task)
                self._train_task(task, slot, view, self.stage2_cfg, self.w_base,
                                 self.projection != "avg", 0)
            self.fusion.requires_grad_(False)
            self.current = self.w_base.clone()
            self.slot_weights = [self.w_base.clone() for _ in self.graph.weights]  # what session 0 serves
            self.slot_templates = [used.clone() for _ in self.graph.weights] if used is not None else []
        else:
            owned = self.own_templates and used is not None
            for j in range(len(self.slot_weights), len(self.graph)):  # this session's nodes, in order
                if self.use_ces:
                    head = self.graph.merged_weights(j, self.w_base, self.lambda1, self.lambda2,
                                                     self.ces_normalize)
                else:
                    head = self.graph.weights[j].clone()
                if owned:
                    head = self._keep_own_templates(head, self.graph.weights[j], session.index)
                    if self.use_ces and self.refit_cfg.steps:
                        head = self._refit(self.graph.names[j], head, session)
                self.current = head
                self.slot_weights.append(self.current.clone())
                if used is not None:
                    self.slot_templates.append(used.clone())
        self.sessions_done = session.index + 1
        self.policy.eval()

    # ------------------------------------------------------------------ own templates
    def _template_mask(self, name: str, templates: torch.Tensor) -> torch.Tensor | None:
        return template_rows(name, templates, action_head(self.policy).horizon)

    def _keep_own_templates(self, head: TensorDict, own: TensorDict, index: int) -> TensorDict:
        """``head`` with the rows of the templates seeded in incremental sessions taken from
        their owner: session ``index``'s from ``own`` (its task's ``W_j``), earlier sessions'
        from the head every seen task used so far (merges and fine-tuning leave them alone)."""
        this = self.template_session == index
        earlier = (self.template_session >= 1) & (self.template_session < index)
        flat, own_flat, old_flat = head.flatten_keys("."), own.flatten_keys("."), self.current.flatten_keys(".")
        for name in flat.keys():
            rows_now, rows_before = self._template_mask(name, this), self._template_mask(name, earlier)
            if rows_now is None:
                continue
            flat[name][rows_now] = own_flat[name][rows_now]
            flat[name][rows_before] = old_flat[name][rows_before]
        return flat.unflatten_keys(".")

    def _refit(self, task_name: str, head: TensorDict, session) -> TensorDict:
        """The new task's prompts and own templates (rows seeded in ``session``) trained on its
        shots against ``head`` (every other parameter frozen at it); ``head`` with those rows
        replaced. No other task acts differently: its prompts, the shared weights and the
        templates it may choose are untouched."""
        slot = self.slots[task_name]
        view = SessionPartition(session.index, {task_name: session.partition.task_buffer(task_name)},
                                session.partition.generator)
        assign_weights(self.policy, head)
        self._freeze_backbone()
        named = dict(self.policy.named_parameters())
        rows = self.template_session == session.index
        masks = {n: m for n in self.weight_names if (m := self._template_mask(n, rows)) is not None}
        params = [*self.prompts.task_parameters(slot), *(named[n].requires_grad_(True) for n in masks)]
        hooks = [named[n].register_hook(lambda g, m=m: g * m.to(g.dtype).view(-1, *[1] * (g.dim() - 1)))
                 for n, m in masks.items()]
        trainer = BCTrainer(self._task_policy(), self.refit_cfg, params=params, logger=self.logger,
                            log_prefix=f"session{session.index}/{task_name}/refit",
                            log_step_offset=self.trained_steps)
        try:
            trainer.fit(view)
        finally:
            for hook in hooks:
                hook.remove()
        self.trained_steps += trainer.step
        self._freeze_backbone()
        out = weights_of(self.policy, self.weight_names).flatten_keys(".")
        kept = head.flatten_keys(".")
        for name, m in masks.items():  # weight decay reaches every row: the others stay exactly as merged
            out[name][~m] = kept[name][~m]
        assign_weights(self.policy, self.w_base)
        return out.unflatten_keys(".")

    def _with_templates(self, weights: TensorDict, templates: torch.Tensor) -> TensorDict:
        """``weights`` acting with only ``templates`` seeded (a task never chooses a template
        seeded after its session)."""
        key = next(n for n in self.weight_names if n.endswith("proto_pos")).rsplit(".", 1)[0] + ".template_used"
        return weights.clone().update(TensorDict({key: templates}, []).unflatten_keys("."))

    def _freeze_backbone(self) -> None:
        for p in self.policy.parameters():
            p.requires_grad_(False)

    def served_heads(self) -> list[TensorDict] | TensorDict:
        """The W each prompt slot acts with (module docstring): one per slot, or the one every
        slot shares."""
        if self.task_heads or self.current is None:  # each seen task its own W
            return list(self.slot_weights)
        return self.current

    def eval_policy(self) -> nn.Module:
        heads = self.served_heads()
        if not (self.own_templates and self.slot_templates):
            return self.policy_with(heads)
        if not isinstance(heads, list):
            heads = [heads] * len(self.slot_weights)
        return self.policy_with([self._with_templates(w, t) for w, t in zip(heads, self.slot_templates)])

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict:
        return {**super().state_dict(), "prompts": self.prompts.state_dict(),
                "fusion": self.fusion.state_dict(), "lookup": self.lookup.state_dict(),
                "graph": self.graph.state_dict(), "slots": dict(self.slots),
                "w_base": None if self.w_base is None else self.w_base.to_dict(),
                "current": None if self.current is None else self.current.to_dict(),
                "slot_weights": [w.to_dict() for w in self.slot_weights],
                "template_session": self.template_session, "slot_templates": list(self.slot_templates),
                "sessions_done": self.sessions_done}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self.prompts.load_state_dict(state["prompts"])
        self.fusion.load_state_dict(state["fusion"])
        self.lookup.load_state_dict(state["lookup"])
        self.graph.load_state_dict(state["graph"])
        self.slots = dict(state["slots"])
        self.w_base = None if state["w_base"] is None else TensorDict(state["w_base"], [])
        self.current = None if state["current"] is None else TensorDict(state["current"], [])
        self.slot_weights = [TensorDict(w, []) for w in state["slot_weights"]]
        self.template_session = state.get("template_session")  # absent in checkpoints before own templates
        self.slot_templates = list(state.get("slot_templates", []))
        self.sessions_done = int(state["sessions_done"])
        if self.sessions_done:
            self._freeze_backbone()
            self.fusion.requires_grad_(False)

    @torch.no_grad()
    def identify(self, td) -> list[tuple[str, bool]]:
        names = {slot: name for name, slot in self.slots.items()}
        picked, _, ambiguous = self.lookup.resolve(td.get("instruction"), observation=self.lookup.observation_of(td))
        return [(names[int(p)], bool(a)) for p, a in zip(picked.reshape(-1), ambiguous.reshape(-1))]

    def extras(self) -> dict:
        """The task relation graph: node names and their prompt-descriptor cosine similarities."""
        if not len(self.graph):
            return {}
        out = {"graph_nodes": list(self.graph.names),
               "prompt_similarity": self.graph.similarity_matrix().tolist()}
        return out

    def describe(self) -> dict:
        out = {**super().describe(), "num_prompts": self.num_prompts, "projection": self.projection,
               "stage2_steps": self.stage2_cfg.steps, "task_heads": self.task_heads,
               "weight_scope": self.weight_scope}
        if self.task_heads:  # a base task keeps W_base (2026-12-25): task_heads runs from before do not resume
            out["base_task_head"] = "w_base"
        if self.lookup.margin:  # absent by default: older runs resume
            out["lookup_margin"] = self.lookup.margin
        if self.own_templates:  # changes what every key-pose run does: runs from before it do not resume
            out["own_templates"] = True
            if self.use_ces:
                out.update(refit_steps=self.refit_cfg.steps, refit_lr=self.refit_cfg.lr)
        if self.use_ces:
            out.update(lambda1=self.lambda1, lambda2=self.lambda2, relation=self.graph.relation,
                       ces_normalize=self.ces_normalize)
        return out


class TOPIC(TSP):
    """TSP + CES: the merged head ``W_hat_j`` acts for every seen task (see module docstring)."""

    name = "topic"
    use_ces = True


__all__ = ["TOPIC", "TSP"]
