"""Base session: train the multi-task policy on a suite's base tasks and evaluate it.

    python recipes/base.py suite=mini
    python recipes/base.py suite=fsail15 train.steps=20000 eval.repeats=5 hydra.run.dir=outputs/base/fsail15/s20000

Writes ``results.json`` (per-task success per repeat, mean and std) and ``policy.pt`` to the
run folder (``outputs/base/<suite>/seed<seed>``); a rerun resumes training from its
checkpoint, which must have been written under the same suite, seed, policy and training
settings (give a run with others its own ``hydra.run.dir``). Evaluation settings may differ:
a rerun of a finished run with other ``eval.*`` only evaluates.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

sys.path.insert(0, str(Path(__file__).resolve().parent))

from utils import (  # noqa: E402
    base_fingerprint,
    bc_config,
    make_base_policy,
    make_eval_config,
    make_logger,
    make_suite,
    make_targets,
)

import topic_rl  # noqa: E402,F401  (Vulkan before sapien)


@hydra.main(config_path="config", config_name="base", version_base="1.3")
def main(cfg: DictConfig) -> None:
    from topic_rl.continual.trainer import BCTrainer
    from topic_rl.data.buffers import build_session_buffers
    from topic_rl.fsail.evaluator import Evaluator
    from topic_rl.io import atomic_write_text
    from topic_rl.logs import library_logs_to
    from topic_rl.modules.text import FrozenTextEncoder

    torch.set_num_threads(int(cfg.get("threads", 1)))
    out = Path(hydra.core.hydra_config.HydraConfig.get().runtime.output_dir)
    library_logs_to(out / "library.log")  # ManiSkill's per-env warnings: not the user's to act on
    suite = make_suite(cfg.suite)
    buffers = build_session_buffers(suite, shots=max(suite.shots), horizon=make_targets(cfg),
                                    seed=cfg.seed, wordings=cfg.get("wordings", "instruction"))
    base = buffers.partition(0)
    policy = make_base_policy(cfg, suite, base, FrozenTextEncoder())
    logger = make_logger(cfg, out, f"base-{suite.name}-seed{cfg.seed}")
    bc = bc_config(cfg.train)
    t0 = time.time()
    trainer = BCTrainer(policy, bc, logger=logger, checkpoint=out / "policy.pt",
                        fingerprint=base_fingerprint(cfg, suite))
    train_stats = trainer.fit(base)
    train_s = time.time() - t0

    t0 = time.time()
    evaluator = Evaluator(suite, make_eval_config(cfg))
    result = evaluator.evaluate(policy, suite.base_tasks)
    eval_s = time.time() - t0
    per_task = {k: {"per_repeat": v.tolist(), "mean": v.mean().item(),
                    "std": v.std(unbiased=False).item()} for k, v in result.items()}
    mean = sum(t["mean"] for t in per_task.values()) / len(per_task)
    if cfg.train_seed_episodes:
        # the same policy from the initial states of its own training demos: the gap to the
        # evaluation seeds separates a policy that cannot execute from one that does not generalise
        for task in suite.base_tasks:
            seeds = base.task_buffer(task.name).episode_seeds()[: cfg.train_seed_episodes]
            per_task[task.name]["train_seeds"] = evaluator.run_episodes(policy, task, seeds).float().mean().item()
    report = {"suite": suite.name, "seed": cfg.seed, "mean_success": mean, "tasks": per_task,
              "train": {**train_stats, "steps": trainer.step, "seconds": train_s},
              "eval_seconds": eval_s, "config": OmegaConf.to_container(cfg)}
    atomic_write_text(out / "results.json", json.dumps(report, indent=1))
    if logger is not None:
        logger.log_scalar("eval/mean_success", mean, step=trainer.step)
        for k, v in per_task.items():
            logger.log_scalar(f"eval/{k}", v["mean"], step=trainer.step)
    train_col = bool(cfg.train_seed_episodes)
    print("| task | success (mean ± std over repeats) |" + (" on training-demo seeds |" if train_col else "")
          + "\n| --- | --- |" + (" --- |" if train_col else ""))
    for k, v in per_task.items():
        print(f"| {k} | {v['mean']:.2f} ± {v['std']:.2f} |" + (f" {v['train_seeds']:.2f} |" if train_col else ""))
    print(f"| **mean** | **{mean:.2f}** |" + (" |" if train_col else ""))
    print(f"train {train_s:.0f} s ({train_stats['samples_per_s']:.0f} samples/s), eval {eval_s:.0f} s; "
          f"{out / 'results.json'}")


if __name__ == "__main__":
    main()
