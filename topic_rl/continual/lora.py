"""TAIL-style per-task low-rank adapters (``lora``): the base policy frozen, one adapter per new task.

TAIL (Liu et al., 2023) adapts a frozen pre-trained policy to each new task with a small
low-rank adapter of its own, and reports no forgetting by construction (an old task's
parameters are never touched). Here:

1. the base session trains the plain policy on the base tasks (the session every method
   shares); after it every policy parameter is frozen, and the base tasks act with it;
2. each incremental task gets LoRA adapters ``W + (alpha / r) B A`` on the ``nn.Linear``
   layers of ``targets`` (``"mvte+head"``: the MVTE's feed-forward layers and the action
   head's; ``"head"``; ``"all"``: every linear layer of the policy), injected by ``peft``
   (:func:`peft.inject_adapter_in_model`, which works on plain ``nn.Module``s) into a copy of
   the frozen policy; only the adapters are trained, on the task's shots, with the session's BC
   settings. The key-pose head's templates (offsets with their gripper commands) that the
   task's own key poses were given (``KeyPoseHead.fit_targets``, in free slots) are trained
   with them (``train_templates``): they are the task's parameters, no other task uses them;
3. the adapters are then folded into that task's copy of the targeted weights (``W + B A``
   times the scale, what ``peft`` computes as the layer's delta weight), and the task acts
   with them through :class:`~topic_rl.modules.policy.PerTaskWeights`: evaluation runs the
   plain policy with swapped weights, no adapter code (the MVTE's inference fast path reads
   the layer weights directly, and would bypass an injected adapter).

The task, and so its weights, is found from the instruction and the observation's layout
by the same :class:`~topic_rl.modules.tsp.InstructionTaskLookup` TSP uses (no task id).
Parameters per task (``describe()``): the adapters' ``r (d_in + d_out)`` per targeted layer,
plus the trained templates.

``nn.MultiheadAttention`` passes its projection weights to a functional kernel, so an adapter
on its ``out_proj`` would never be called; its layers are not targets.

Example:
    >>> from topic_rl.continual import make_strategy  # doctest: +SKIP
    >>> strategy = make_strategy("lora", policy, encoder, rank=8, targets="mvte+head")  # doctest: +SKIP
"""

from __future__ import annotations

import copy
from dataclasses import replace

import torch
from tensordict import TensorDict
from torch import nn

from topic_rl.continual.base import Strategy, require_positive
from topic_rl.continual.trainer import BCTrainer
from topic_rl.data.buffers import SessionPartition
from topic_rl.modules.keypose_head import KEYPOSE_TEMPLATE_PARAMS
from topic_rl.modules.policy import (
    PerTaskWeights,
    action_head,
    instructions_of,
    policy_encoder,
    template_state,
    weights_of,
)
from topic_rl.modules.tsp import InstructionTaskLookup, observation_signature

TASK_KEY = "task_index"
TARGETS = ("mvte+head", "head", "all")


def lora_targets(policy: nn.Module, targets: str = "mvte+head") -> list[str]:
    """Names of the ``nn.Linear`` modules of ``policy`` that get adapters (module docstring).

    Only plain ``nn.Linear`` counts: ``nn.MultiheadAttention``'s ``out_proj`` (a subclass)
    is called through a functional kernel that reads its weight, not its forward.
    """
    if targets not in TARGETS:
        raise ValueError(f"method.options.targets must be one of {TARGETS}, got {targets!r}")
    scopes: list[nn.Module] = [policy]
    if targets != "all":
        scopes = [action_head(policy)] + ([policy_encoder(policy)] if targets == "mvte+head" else [])
    inside = {id(m) for scope in scopes for m in scope.modules()}
    return [name for name, m in policy.named_modules() if type(m) is nn.Linear and id(m) in inside]


class LoRA(Strategy):
    """Per-task low-rank adapters on the frozen base policy (see module docstring).

    Args:
        rank: r of every adapter.
        alpha: LoRA's scale numerator (the update is ``alpha / rank * B A``).
        targets: which linear layers get adapters: ``"mvte+head"`` | ``"head"`` | ``"all"``.
        dropout: dropout on the adapters' input while training.
        train_templates: train the key-pose templates seeded for the task with its adapters.
        lr: the adapters' learning rate (``None``: the session's); adapters that start at
            ``B = 0`` move little at a full fine-tuning rate (BENCHMARKS.md, "lora and packnet").
        lookup_margin: as TSP's (picks closer than this are counted ambiguous; 0: off).
    """

    name = "lora"

    def __init__(self, policy, encoder, *, rank: int = 8, alpha: float = 16.0, targets: str = "mvte+head",
                 dropout: float = 0.0, train_templates: bool = True, lr: float | None = None,
                 lookup_margin: float = 0.0, **kwargs):
        super().__init__(policy, encoder, **kwargs)
        require_positive(rank=rank, alpha=alpha, lr=lr)
        if lr is not None:
            self.session_cfg = replace(self.session_cfg, lr=float(lr))
        if not 0 <= dropout < 1:
            raise ValueError(f"method.options.dropout must be in [0, 1), got {dropout}")
        self.rank, self.alpha, self.targets, self.dropout = int(rank), float(alpha), targets, float(dropout)
        self.train_templates = train_templates
        self.target_modules = lora_targets(policy, targets)
        if not self.target_modules:
            raise ValueError(f"method.options.targets={targets!r}: this policy has no linear layer there")
        head_params = {f"module.{len(policy.module) - 1}.module.{n}" for n in KEYPOSE_TEMPLATE_PARAMS}
        self.template_names = sorted(n for n, _ in policy.named_parameters() if n in head_params)
        # what one task's weights hold: every targeted weight, and the head's templates with
        # which of them are seeded (later sessions seed more in the shared head)
        self.weight_names = [f"{m}.weight" for m in self.target_modules]
        self.lookup = InstructionTaskLookup(instructions_of(policy), encoder, out_key=TASK_KEY, margin=lookup_margin)
        self.slots: dict[str, int] = {}
        self.task_weights: list[TensorDict] = []  # per lookup slot
        self.adapter_params: dict[str, int] = {}  # per incremental task: trained numbers
        self.sessions_done = 0

    # ------------------------------------------------------------------ tasks
    def _register(self, task, seen) -> int:
        slot = len(self.slots)
        self.lookup.register(slot, [task.instruction_id, *task.paraphrase_ids])
        self.lookup.set_signature(slot, observation_signature(seen["observation"]))
        self.lookup.register_scene(slot, seen["observation"], seen["episode"])
        self.slots[task.name] = slot
        return slot

    def _adapted_copy(self) -> tuple[nn.Module, list[nn.Parameter]]:
        """A copy of the frozen policy with fresh adapters on the targets, and what trains."""
        from peft import LoraConfig, inject_adapter_in_model

        model = copy.deepcopy(self.policy)
        config = LoraConfig(r=self.rank, lora_alpha=self.alpha, lora_dropout=self.dropout,
                            target_modules=list(self.target_modules), bias="none")
        inject_adapter_in_model(config, model)  # freezes everything but the adapters
        params = [p for n, p in model.named_parameters() if "lora_" in n]
        if self.train_templates:
            for name in self.template_names:
                params.append(model.get_parameter(name).requires_grad_(True))
        return model, params

    def _weights(self) -> TensorDict:
        """The frozen policy's targeted weights and its templates, as they are now."""
        return weights_of(self.policy, self.weight_names).update(template_state(self.policy))

    @torch.no_grad()
    def _folded(self, model: nn.Module) -> TensorDict:
        """The task's weights: each target's ``W + delta`` and the templates, as trained."""
        out = self._weights().flatten_keys(".")
        for name in self.target_modules:
            layer = model.get_submodule(name)
            out[f"{name}.weight"] = out[f"{name}.weight"] + layer.get_delta_weight("default").to(out[f"{name}.weight"])
        for name in self.template_names:
            out[name] = model.get_parameter(name).detach().clone()
        return out.unflatten_keys(".")

    def _train_task(self, task, view, session: int) -> TensorDict:
        model, params = self._adapted_copy()
        trainer = BCTrainer(model, self.session_cfg, params=params, logger=self.logger,
                            log_prefix=f"session{session}/{task.name}/train", log_step_offset=self.trained_steps)
        trainer.fit(view)
        self.trained_steps += trainer.step
        self.adapter_params[task.name] = sum(p.numel() for p in params)
        return self._folded(model)

    # ------------------------------------------------------------------ session hooks
    def fit(self, session, checkpoint=None) -> dict:
        if session.index == 0:
            return super().fit(session, checkpoint)  # the shared base session
        part = session.partition
        for task in session.new_tasks:
            seen = part.task_buffer(task.name)[:]
            slot = self._register(task, seen)
            view = SessionPartition(session.index, {task.name: part.task_buffer(task.name)}, part.generator)
            weights = self._train_task(task, view, session.index)
            assert slot == len(self.task_weights)
            self.task_weights.append(weights)
        return {}

    def end_session(self, session) -> None:
        if session.index == 0:
            for p in self.policy.parameters():
                p.requires_grad_(False)
            base = self._weights()
            for task in session.new_tasks:  # every base task acts with the base policy itself
                self._register(task, session.partition.task_buffer(task.name)[:])
                self.task_weights.append(base)
        self.sessions_done = session.index + 1
        self.policy.eval()

    def eval_policy(self) -> nn.Module:
        return PerTaskWeights(self.policy, self.policy, self.task_weights, task_module=self.lookup,
                              task_key=TASK_KEY).eval()

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict:
        return {**super().state_dict(), "lookup": self.lookup.state_dict(), "slots": dict(self.slots),
                "task_weights": [w.to_dict() for w in self.task_weights],
                "adapter_params": dict(self.adapter_params), "sessions_done": self.sessions_done}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self.lookup.load_state_dict(state["lookup"])
        self.slots = dict(state["slots"])
        self.task_weights = [TensorDict(w, []) for w in state["task_weights"]]
        self.adapter_params = dict(state["adapter_params"])
        self.sessions_done = int(state["sessions_done"])
        if self.sessions_done:
            for p in self.policy.parameters():
                p.requires_grad_(False)

    @torch.no_grad()
    def identify(self, td) -> list[tuple[str, bool]]:
        names = {slot: name for name, slot in self.slots.items()}
        picked, _, ambiguous = self.lookup.resolve(td.get("instruction"), observation=self.lookup.observation_of(td))
        return [(names[int(p)], bool(a)) for p, a in zip(picked.reshape(-1), ambiguous.reshape(-1))]

    def extras(self) -> dict:
        return {"adapter_params": dict(self.adapter_params)} if self.adapter_params else {}

    def describe(self) -> dict:
        out = {**super().describe(), "rank": self.rank, "alpha": self.alpha, "targets": self.targets,
               "lr": self.session_cfg.lr,
               "dropout": self.dropout, "train_templates": self.train_templates,
               "target_modules": len(self.target_modules),
               "adapter_params_per_task": lora_param_count(self.policy, self.target_modules, self.rank)}
        if self.lookup.margin:
            out["lookup_margin"] = self.lookup.margin
        return out


def lora_param_count(policy: nn.Module, targets: list[str], rank: int) -> int:
    """Adapter numbers per task: ``r (d_in + d_out)`` summed over the targeted layers."""
    return sum(rank * (m.in_features + m.out_features) for m in (policy.get_submodule(t) for t in targets))


__all__ = ["LoRA", "TARGETS", "lora_param_count", "lora_targets"]
