"""Demonstrations as TensorDicts on disk, and session-partitioned replay buffers."""

from topic_rl.data.store import DemoCacheError, cache_root, load_demos

__all__ = ["DemoCacheError", "cache_root", "load_demos"]
