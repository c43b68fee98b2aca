"""make_* factories shared by the recipes (suite, buffers, policy, logger)."""

from __future__ import annotations

import os
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]


def make_suite(name: str):
    from topic_rl.envs import load_suite

    path = Path(name)
    if not path.suffix:
        path = REPO / "envs" / f"{name}.yaml"
    return load_suite(path)


def make_base_policy(cfg, suite, partition, encoder):
    """The plain policy, its state tokenizer registered and normalised on ``partition``."""
    from topic_rl.modules.policy import make_policy, state_tokenizer

    sample = partition.sample(len(partition.task_names))
    entries = {k for td in sample.tensordicts for k in td["observation"].keys(True, True)}
    torch.manual_seed(cfg.seed)
    policy = make_policy(suite.instructions, encoder, entries, action_dim=suite.action_dim or
                         sample.tensordicts[0]["action"].shape[-1], horizon=cfg.policy.horizon,
                         width=cfg.policy.width, depth=cfg.policy.depth, heads=cfg.policy.heads,
                         max_tokens=cfg.policy.max_tokens, max_entry_dim=cfg.policy.max_entry_dim)
    tokenizer = state_tokenizer(policy)
    tokenizer.fit_normalization(partition.task_buffer(t)[:]["observation"] for t in partition.task_names)
    return policy


def make_logger(cfg, out_dir: Path, name: str):
    """TorchRL logger: wandb offline unless a key is set (no network needed), or csv."""
    if not cfg.logger.backend:
        return None
    from torchrl.record.loggers import get_logger

    kwargs = {}
    if cfg.logger.backend == "wandb":
        os.environ.setdefault("WANDB_SILENT", "true")
        kwargs["wandb_kwargs"] = {"offline": not os.environ.get("WANDB_API_KEY"),
                                  "project": cfg.logger.project}
    return get_logger(cfg.logger.backend, str(out_dir), name, **kwargs)
