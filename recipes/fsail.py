"""One FSAIL run: a continual-learning method through every session of a suite.

    python recipes/fsail.py method=finetune suite=mini shots=1 seed=0
    python recipes/fsail.py method=replay suite=fsail15 shots=5 seed=2 eval.repeats=5

Writes ``results.json`` (accuracy matrix, metrics, config, versions, wall times) and a
checkpoint after every session to ``<out_root>/<method>/<shots>shot/seed<seed>``; a rerun
resumes at the first unfinished session. The base session is trained once per (suite, seed,
policy and base-training settings, and ``base_tasks`` where set) in ``<out_root>/base/`` and
shared by every method whose base session is the plain one (``Strategy.base_signature()``
is ``None``; a strategy whose stage 1 differs names it there and gets a base of its own).
"""

from __future__ import annotations

import json
import sys
from dataclasses import replace
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

sys.path.insert(0, str(Path(__file__).resolve().parent))

from utils import (  # noqa: E402
    base_session_policy,
    bc_config,
    config_hash,
    make_cfg_policy,
    make_eval_config,
    make_logger,
    make_suite,
    make_targets,
    write_base_fingerprint,
)

import topic_rl  # noqa: E402,F401  (Vulkan before sapien)

# ablation configs pair lambda2 = 1 - lambda1 (paper Table 5)
if not OmegaConf.has_resolver("one_minus"):
    OmegaConf.register_new_resolver("one_minus", lambda x: round(1.0 - float(x), 10))


def run(cfg: DictConfig) -> float:
    """Run (or resume) one job; returns its Average Acc. (for Hydra sweepers)."""
    from topic_rl.continual import make_strategy
    from topic_rl.fsail.evaluator import Evaluator
    from topic_rl.fsail.runner import run_fsail
    from topic_rl.fsail.stream import FSAILStream
    from topic_rl.logs import library_logs_to
    from topic_rl.modules.text import FrozenTextEncoder

    torch.set_num_threads(1)
    out = Path(hydra.core.hydra_config.HydraConfig.get().runtime.output_dir)
    library_logs_to(out / "library.log")  # ManiSkill's per-env warnings: not the user's to act on
    full_suite = make_suite(cfg.suite)
    suite = full_suite.with_base_tasks(cfg.base_tasks) if cfg.get("base_tasks") else full_suite
    encoder = FrozenTextEncoder()
    policy = make_cfg_policy(cfg, suite, encoder)
    logger = make_logger(cfg, out, f"{cfg.method.name}-{suite.name}-{cfg.shots}shot-seed{cfg.seed}")
    # progress bars off: jobs side by side on one terminal print one line per session instead
    progress = {"progress": bool(cfg.get("progress", True))}
    strategy = make_strategy(cfg.method.name, policy, encoder, base=replace(bc_config(cfg.train), **progress),
                             session=replace(bc_config(cfg.session), **progress), logger=logger,
                             **OmegaConf.to_container(cfg.method.options, resolve=True))
    wordings = cfg.get("wordings", "instruction")
    stream = FSAILStream(suite, cfg.shots, seed=cfg.seed, horizon=make_targets(cfg),
                         memory_per_task=strategy.memory_per_task, access=strategy.access, wordings=wordings)
    evaluator = Evaluator(suite, replace(make_eval_config(cfg), **progress))
    suite_text = Path(suite.path).read_text()
    extra = [] if suite is full_suite else [cfg.base_tasks]
    if wordings != "instruction":  # the base session trains on them too: its own folder
        extra.append({"wordings": wordings})
    signature = strategy.base_signature()
    if signature is not None:  # a method-specific base session gets its own folder
        extra.append(signature)
    base_key = config_hash(suite_text, cfg.seed, base_session_policy(cfg.policy), cfg.train, *extra)
    base_dir = Path(cfg.out_root) / "base" / f"seed{cfg.seed}-{base_key}"
    write_base_fingerprint(base_dir, cfg, suite)
    # settings that change no result, and wordings at its default (runs from before it resume)
    identity = OmegaConf.masked_copy(cfg, [k for k in cfg if k not in ("logger", "out_root", "shot_seed_episodes", "progress", "base_threads")
                                           and not (k == "wordings" and cfg[k] == "instruction")])
    result = run_fsail(strategy, stream, evaluator, out_dir=out, logger=logger, base_dir=base_dir,
                       run_info={"config": OmegaConf.to_container(cfg, resolve=True),
                                 "identity": OmegaConf.to_container(identity, resolve=True)},
                       shot_seed_episodes=cfg.shot_seed_episodes, base_threads=cfg.get("base_threads"))
    m = result["metrics"]
    print(f"{cfg.method.name} {suite.name} {cfg.shots}-shot seed {cfg.seed}: per-session accuracy "
          + " ".join(f"{100 * v:.1f}" for v in m["per_session_acc"])
          + f" | Average Acc. {100 * m['average_acc']:.1f} | {out / 'results.json'}")
    for t, rates in (result["shot_seed_success"] or {}).items():
        print(f"session {t}, from the new tasks' own shot seeds: "
              + ", ".join(f"{k} {v:.2f}" for k, v in rates.items()))
    if logger is not None:
        logger.log_scalar("fsail/average_acc", m["average_acc"], step=len(m["per_session_acc"]))
    (out / "config.json").write_text(json.dumps(OmegaConf.to_container(cfg, resolve=True), indent=1))
    return m["average_acc"]


main = hydra.main(config_path="config", config_name="fsail", version_base="1.3")(run)

if __name__ == "__main__":
    main()
