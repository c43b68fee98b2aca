"""Replay: fine-tuning with a declared, bounded memory of earlier tasks' demos mixed in.

The stream keeps ``memory_per_task`` demos of every task of a closed session (the FSAIL
protocol's one exemption, reported in every result); each incremental batch takes
``replay_fraction`` of its samples from that memory, balanced over the stored tasks.
"""

from __future__ import annotations

from topic_rl.continual.base import MixedSource, Strategy


class Replay(Strategy):
    """Fine-tuning plus a per-task-bounded replay memory (see module docstring)."""

    name = "replay"

    def __init__(self, policy, encoder, *, memory_per_task: int = 2, replay_fraction: float = 0.5,
                 **kwargs):
        super().__init__(policy, encoder, **kwargs)
        if memory_per_task < 1:
            raise ValueError(f"replay needs memory_per_task >= 1, got {memory_per_task}")
        if not 0 < replay_fraction < 1:
            raise ValueError(f"replay_fraction must be in (0, 1), got {replay_fraction}")
        self.memory_per_task = memory_per_task  # read by the stream: the declared memory
        self.replay_fraction = replay_fraction

    def training_source(self, session):
        if session.index == 0 or session.memory is None or not len(session.memory):
            return session.partition
        return MixedSource([session.partition, session.memory],
                           [1 - self.replay_fraction, self.replay_fraction])

    def describe(self) -> dict:
        return {**super().describe(), "replay_fraction": self.replay_fraction}
