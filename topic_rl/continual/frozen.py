"""The frozen base policy: the reference of learning nothing after the base session."""

from __future__ import annotations

from topic_rl.continual.base import Strategy
from topic_rl.continual.trainer import fit_normalization


class Frozen(Strategy):
    """The base session's policy, never trained again: every later session only registers its
    new tasks' state entries (so their observations can be read) and evaluates. Its Average
    Acc. is what a method scores by keeping the base tasks and learning no new one; under
    FSAIL's mean over seen tasks that is far above fine-tuning, which forgets. A reference row,
    not a continual method (reports mark it; Final Improv. is not given for it).

    Unlike the other methods, no key-pose templates are seeded for the new tasks: an untrained
    template's logit row would be a candidate for every task, and the policy would no longer
    be the base session's.

    Example:
        >>> from topic_rl.continual import make_strategy  # doctest: +SKIP
        >>> strategy = make_strategy("frozen", policy, encoder)  # doctest: +SKIP
    """

    name = "frozen"
    reference = True

    def begin_session(self, session) -> None:
        if session.index == 0:
            return super().begin_session(session)
        fit_normalization(self.policy, session.partition, self.encoder, actions=False, seed_templates=False)

    def fit(self, session, checkpoint=None) -> dict:
        if session.index == 0:
            return super().fit(session, checkpoint)
        return {}
