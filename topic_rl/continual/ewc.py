"""EWC: fine-tuning with a quadratic penalty on parameters important to earlier sessions."""

from __future__ import annotations

from topic_rl.continual.base import Strategy, bc_loss_fn, fisher_batches, require_positive
from topic_rl.objectives.ewc import EWCLoss


class EWC(Strategy):
    """Fine-tuning + :class:`~topic_rl.objectives.EWCLoss`, consolidated after every session.

    Args:
        ewc_weight: the penalty's lambda (importance is normalised to mean 1).
        fisher_batches: batches of the session's data the importance is averaged over.
        fisher_batch_size: their size.
        decay: importance of earlier sessions is multiplied by this before adding the new one.
    """

    name = "ewc"

    def __init__(self, policy, encoder, *, ewc_weight: float = 1.0, fisher_batches: int = 16,
                 fisher_batch_size: int = 64, decay: float = 1.0, **kwargs):
        super().__init__(policy, encoder, **kwargs)
        require_positive(fisher_batches=fisher_batches, fisher_batch_size=fisher_batch_size)
        self.fisher_batches, self.fisher_batch_size = fisher_batches, fisher_batch_size
        self.ewc = EWCLoss(dict(policy.named_parameters()), weight=ewc_weight, decay=decay)

    def penalties(self, session):
        return [self.ewc] if self.ewc.active else []

    def end_session(self, session) -> None:
        self.policy.train()  # the same mode the loss was trained in
        batches = fisher_batches(session.partition, self.fisher_batches, self.fisher_batch_size)
        self.ewc.consolidate(bc_loss_fn(self.policy, self.base_cfg.loss_function), batches)
        self.policy.eval()

    def state_dict(self) -> dict:
        return {**super().state_dict(), "ewc": self.ewc.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        # the policy may have grown (new entry names): re-bind the parameters by name
        self.ewc.params = dict(self.policy.named_parameters())
        self.ewc.load_state_dict(state["ewc"])

    def describe(self) -> dict:
        return {**super().describe(), "ewc_weight": self.ewc.weight, "decay": self.ewc.decay}
