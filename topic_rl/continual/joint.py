"""Joint training: the oracle upper bound that sees every session's data (not continual)."""

from __future__ import annotations

from topic_rl.continual.base import MixedSource, Strategy


class Joint(Strategy):
    """After session t, BC on the data of sessions 0..t together, balanced over all tasks.

    The stream opens it with ``access="joint"`` (nothing locked); every report marks it as a
    reference, not a continual method.
    """

    name = "joint"
    access = "joint"
    reference = True

    def training_source(self, session):
        parts = session.seen_partitions or (session.partition,)
        if len(parts) == 1:
            return parts[0]
        return MixedSource(parts, [len(p.task_names) for p in parts])
