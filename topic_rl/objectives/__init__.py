"""Losses beyond torchrl's: the EWC penalty."""

from topic_rl.objectives.ewc import EWCLoss

__all__ = ["EWCLoss"]
