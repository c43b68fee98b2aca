"""One interface for every continual-learning method, and the plain fine-tuning baseline.

A strategy owns the policy and runs, for each :class:`~topic_rl.fsail.stream.Session`:
``begin_session`` (register the new tasks' state entries, fit their normalisation on the
session's data), ``fit`` (train on what the session gives it) and ``end_session`` (whatever
the method keeps: importance, keys, merged weights). ``eval_policy()`` is what the evaluator
rolls out. ``state_dict``/``load_state_dict`` hold everything a resumed run needs.

Class attributes declare what the method may see: ``memory_per_task`` (the replay
exemption, 0 = none) and ``access`` (``"joint"`` only for the oracle reference, which sets
``reference = True`` so reports label it).

Example:
    >>> from topic_rl.continual import make_strategy  # doctest: +SKIP
    >>> strategy = make_strategy("finetune", policy, encoder, base=BCConfig(steps=3000),
    ...                          session=BCConfig(steps=300))  # doctest: +SKIP
    >>> run_fsail(strategy, stream, evaluator, out_dir="outputs/run")  # doctest: +SKIP
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch
from tensordict import LazyStackedTensorDict
from torch import nn

from topic_rl.continual.trainer import (
    LOSS_WEIGHT_KEY,
    BCConfig,
    BCTrainer,
    batch_bc_loss,
    fit_normalization,
    make_bc_loss,
)


def require_positive(**options) -> None:
    """Refuse an option that must be a positive number, naming its config key (checked when a
    strategy is built, not sessions later when it is first used); ``None`` passes."""
    for key, value in options.items():
        if value is not None and not value > 0:
            raise ValueError(f"method.options.{key} must be positive, got {value}")


class MixedSource:
    """Batches drawn from several sources (partitions, a replay memory), by fixed fractions.

    Source ``k`` gives ``fractions[k]`` of the samples, balanced over its own tasks, and its
    task sub-batches carry ``fractions[k]`` of the BC loss between them (``loss_weight``,
    read by :func:`~topic_rl.continual.trainer.batch_bc_loss`): the loss follows the
    fractions however many tasks each source holds. The batch is a lazy stack of every
    source's task sub-batches, which may differ in size.
    """

    def __init__(self, sources: Sequence, fractions: Sequence[float]):
        if len(sources) != len(fractions) or not sources:
            raise ValueError("MixedSource needs one fraction per source")
        if any(f <= 0 for f in fractions):
            raise ValueError(f"MixedSource fractions must be positive, got {list(fractions)}")
        total = float(sum(fractions))
        self.sources, self.fractions = list(sources), [f / total for f in fractions]

    def sample(self, batch_size: int) -> LazyStackedTensorDict:
        parts = []
        for source, frac in zip(self.sources, self.fractions):
            n = max(len(source.task_names), int(round(batch_size * frac)))
            tasks = source.sample(n).tensordicts
            for td in tasks:
                td.set(LOSS_WEIGHT_KEY, torch.full(td.batch_size, frac / len(tasks)))
            parts.extend(tasks)
        return LazyStackedTensorDict.lazy_stack(parts, dim=0)


class Strategy:
    """Base class; :class:`Finetune` is the plain method (see module docstring).

    Args:
        policy: the policy from :func:`topic_rl.modules.policy.make_policy`.
        encoder: the frozen text encoder (embeds new tasks' state-entry names).
        base: BC settings of the base session.
        session: BC settings of every incremental session.
        logger: a TorchRL logger, or ``None``.
    """

    name = "strategy"
    memory_per_task = 0
    access = "continual"
    reference = False

    def __init__(self, policy: nn.Module, encoder, *, base: BCConfig | None = None,
                 session: BCConfig | None = None, logger=None, **options):
        if options:
            raise TypeError(f"{type(self).__name__} has no option(s) {sorted(options)}: its options are "
                            f"the keyword arguments of {type(self).__module__}.{type(self).__name__} "
                            f"(recipes/config/method/{self.name}.yaml lists them)")
        self.policy, self.encoder, self.logger = policy, encoder, logger
        self.base_cfg = base or BCConfig()
        self.session_cfg = session or BCConfig(steps=300, warmup_steps=20)
        self.trained_steps = 0  # over all sessions, for the logger's step axis

    # ------------------------------------------------------------------ session hooks
    def begin_session(self, session) -> None:
        """Register the new tasks' state entries and fit their normalisation (and, in the base
        session, the action normalisation: later sessions keep it)."""
        fit_normalization(self.policy, session.partition, self.encoder,
                          actions=session.index == 0 and self.base_cfg.action_norm)

    def training_source(self, session):
        """What :meth:`fit` samples from (default: the session's own partition)."""
        return session.partition

    def trainable(self, session) -> list[nn.Parameter]:
        """Parameters :meth:`fit` trains (default: every trainable one)."""
        return [p for p in self.policy.parameters() if p.requires_grad]

    def train_module(self, session) -> nn.Module:
        """The module the BC loss calls (default: the policy)."""
        return self.policy

    def penalties(self, session) -> list:
        return []

    def fit(self, session, checkpoint: str | Path | None = None) -> dict:
        """BC on :meth:`training_source`; ``checkpoint`` makes the session's training resumable."""
        cfg = self.base_cfg if session.index == 0 else self.session_cfg
        trainer = BCTrainer(self.train_module(session), cfg, params=self.trainable(session),
                            logger=self.logger, checkpoint=checkpoint,
                            penalties=self.penalties(session), log_prefix=f"session{session.index}/train",
                            log_step_offset=self.trained_steps)
        stats = trainer.fit(self.training_source(session))
        self.trained_steps += trainer.step
        return stats

    def end_session(self, session) -> None:
        pass

    def eval_policy(self) -> nn.Module:
        return self.policy

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict:
        return {"policy": self.policy.state_dict(), "trained_steps": self.trained_steps}

    def load_state_dict(self, state: dict) -> None:
        self.policy.load_state_dict(state["policy"])
        self.trained_steps = int(state.get("trained_steps", 0))

    def base_signature(self) -> dict | None:
        """What, beyond the policy and its base-training settings, makes this method's base
        session its own; ``None`` (default): the plain base policy, shared by every method."""
        return None

    def base_state(self) -> dict:
        """What a shared base session stores (default: the policy's state dict)."""
        return self.policy.state_dict()

    def load_base_state(self, state: dict) -> None:
        """Load what :meth:`base_state` returned (after :meth:`begin_session` of session 0)."""
        self.policy.load_state_dict(state)

    def extras(self) -> dict:
        """Method-specific results for ``results.json`` (JSON-able), e.g. TOPIC's graph."""
        return {}

    def identify(self, td) -> list[tuple[str, bool]] | None:
        """For a method that finds the task from the instruction and observation (TSP, TOPIC):
        per row of ``td``, the task whose prompts and head act, and whether the pick was
        ambiguous. ``None``: the method picks no task (one policy for all)."""
        return None

    def describe(self) -> dict:
        """What a report records about the method."""
        return {"name": self.name, "memory_per_task": self.memory_per_task, "access": self.access,
                "reference": self.reference}


class Finetune(Strategy):
    """The plain transformer policy: base multi-task BC, then BC on each new session's data."""

    name = "finetune"


def fisher_batches(source, count: int, batch_size: int):
    """``count`` batches of ``source`` (for importance estimates)."""
    return [source.sample(batch_size) for _ in range(count)]


def bc_loss_fn(module: nn.Module, loss_function: str = "l1"):
    """A callable batch -> mean BC loss over its task sub-batches."""
    loss = make_bc_loss(module, loss_function)
    return lambda batch: batch_bc_loss(loss, batch)
