"""Continual-learning strategies (one interface), the BC trainer, CES.

Example:
    >>> from topic_rl.continual import STRATEGIES
    >>> sorted(STRATEGIES)
    ['ewc', 'finetune', 'frozen', 'joint', 'lora', 'packnet', 'replay', 'sprompts', 'topic', 'tsp']
"""

from topic_rl.continual.base import Finetune, MixedSource, Strategy
from topic_rl.continual.ewc import EWC
from topic_rl.continual.frozen import Frozen
from topic_rl.continual.joint import Joint
from topic_rl.continual.lora import LoRA
from topic_rl.continual.packnet import PackNet
from topic_rl.continual.replay import Replay
from topic_rl.continual.sprompts import SPrompts
from topic_rl.continual.topic import TOPIC, TSP

STRATEGIES: dict[str, type[Strategy]] = {
    cls.name: cls for cls in (Finetune, Replay, EWC, SPrompts, TSP, TOPIC, LoRA, PackNet, Joint, Frozen)
}


def make_strategy(name: str, policy, encoder, **kwargs) -> Strategy:
    """The strategy called ``name`` (one of :data:`STRATEGIES`)."""
    if name not in STRATEGIES:
        raise ValueError(f"unknown method {name!r}; choose one of {sorted(STRATEGIES)}")
    return STRATEGIES[name](policy, encoder, **kwargs)


__all__ = ["EWC", "Finetune", "Frozen", "Joint", "LoRA", "MixedSource", "PackNet", "Replay", "SPrompts", "STRATEGIES", "Strategy",
           "TOPIC", "TSP", "make_strategy"]
