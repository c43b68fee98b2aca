"""Losses beyond torchrl's: the EWC penalty and the key-pose BC loss."""

from topic_rl.objectives.ewc import EWCLoss
from topic_rl.objectives.keypose import KeyPoseLoss

__all__ = ["EWCLoss", "KeyPoseLoss"]
