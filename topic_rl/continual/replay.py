"""Replay: fine-tuning with a declared, bounded memory of earlier tasks' demos mixed in.

The stream keeps ``memory_per_task`` demos of every task of a closed session (the FSAIL
protocol's one exemption, reported in every result); each incremental batch takes
``replay_fraction`` of its samples and of its BC loss from that memory, balanced over the
stored tasks (``None``: every seen task weighs the same, memory and current alike).
"""

from __future__ import annotations

from topic_rl.continual.base import MixedSource, Strategy


class Replay(Strategy):
    """Fine-tuning plus a per-task-bounded replay memory (see module docstring)."""

    name = "replay"

    def __init__(self, policy, encoder, *, memory_per_task: int = 2,
                 replay_fraction: float | None = 0.5, **kwargs):
        super().__init__(policy, encoder, **kwargs)
        if memory_per_task < 1:
            raise ValueError(f"replay needs memory_per_task >= 1, got {memory_per_task}")
        if replay_fraction is not None and not 0 < replay_fraction < 1:
            raise ValueError(f"method.options.replay_fraction must be in (0, 1) or null (every seen "
                             f"task weighs the same), got {replay_fraction}")
        self.memory_per_task = memory_per_task  # read by the stream: the declared memory
        self.replay_fraction = replay_fraction

    def training_source(self, session):
        if session.index == 0 or session.memory is None or not len(session.memory):
            return session.partition
        sources = [session.partition, session.memory]
        if self.replay_fraction is None:
            return MixedSource(sources, [len(s.task_names) for s in sources])
        return MixedSource(sources, [1 - self.replay_fraction, self.replay_fraction])

    def describe(self) -> dict:
        # in the run fingerprint: checkpoints of runs that weighed every seen task the same
        # (before the fraction set the loss's share) lack it, so they refuse to resume
        return {**super().describe(), "replay_fraction": self.replay_fraction,
                "mixing": "samples_and_loss"}
