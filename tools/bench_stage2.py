"""What TSP's stage 2 costs and gains, in BC loss on each base task's own demos.

Loads a finished (or checkpointed) ``tsp``/``topic`` run folder (``results.json`` and
``checkpoint.pt`` of ``recipes/fsail.py``) and, for every base task, evaluates the BC loss
(the training loss: L1 in normalised action units; eval mode, so no observation noise) on
fixed batches of that task's demos under four policies:

- ``plain``: the base policy, no prompts (``W_base``);
- ``fresh``: fresh prompts (the stage's starting point: random) and ``W_base``;
- ``prompts``: the task's trained prompts with ``W_base``;
- ``own``: the task's trained prompts with its own stage-2 ``W_i`` (its node in the task graph);
- ``shared`` (from a checkpoint after session 1 on, one shared head): the task's prompts with
  the head every seen task acts with at that checkpoint (``topic``: the CES merge).

``--episodes N`` also rolls out every base task (its run's evaluation seeds and settings, the
base session's templates) with its prompts under ``own`` (each base task its own ``W_i``: what
session 0 served before 2026-12-24) and under ``prompts`` (``W_base``: what it serves since):
``success`` in the JSON.

``fresh / plain`` above 1 means that adding prompts to the frozen base encoder makes it worse
before stage 2 trains anything; ``own / plain`` above 1 means stage 2 did not recover it.
Last line: JSON with the per-task losses and the mean ratios.

    python tools/bench_stage2.py outputs/fsail15_low/topic/1shot/seed0 [--batches 4] [--episodes 5]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

import topic_rl  # noqa: F401  (Vulkan before sapien)

REPO = Path(__file__).resolve().parents[1]


def run_config(run: Path, methods: tuple[str, ...] = ("tsp", "topic")):
    """The config a run folder of ``recipes/fsail.py`` ran with (its ``results.json``), of one
    of ``methods``; refused with what to pass where the folder is not such a run."""
    from omegaconf import OmegaConf

    results, ckpt = run / "results.json", run / "checkpoint.pt"
    for path in (results, ckpt):
        if not path.is_file():
            raise SystemExit(f"{path}: missing; pass the folder of a {'/'.join(methods)} run of recipes/fsail.py")
    cfg = OmegaConf.create(json.loads(results.read_text())["config"])
    if cfg.method.name not in methods:
        raise SystemExit(f"{results}: a {cfg.method.name} run; this tool reads {'/'.join(methods)} runs only")
    return cfg


def run_evaluator(run: Path, episodes: int):
    """An :class:`~topic_rl.fsail.evaluator.Evaluator` with the run's evaluation settings and
    seeds, ``episodes`` per task, one repeat."""
    from dataclasses import replace

    sys.path.insert(0, str(REPO / "recipes"))
    from utils import make_eval_config, make_suite

    from topic_rl.fsail.evaluator import Evaluator

    cfg = run_config(run)
    return Evaluator(make_suite(cfg.suite), replace(make_eval_config(cfg), episodes=episodes, repeats=1, progress=False))


def load_run(run: Path):
    """The run's strategy (state from its checkpoint) and its stream."""
    from omegaconf import OmegaConf

    from topic_rl.continual import make_strategy
    from topic_rl.fsail.stream import FSAILStream
    from topic_rl.modules.text import FrozenTextEncoder

    sys.path.insert(0, str(REPO / "recipes"))
    from utils import bc_config, make_cfg_policy, make_suite, make_targets

    cfg = run_config(run)
    suite = make_suite(cfg.suite)
    encoder = FrozenTextEncoder()
    policy = make_cfg_policy(cfg, suite, encoder)
    strategy = make_strategy(cfg.method.name, policy, encoder, base=bc_config(cfg.train),
                             session=bc_config(cfg.session), logger=None,
                             **OmegaConf.to_container(cfg.method.options, resolve=True))
    strategy.load_state_dict(torch.load(run / "checkpoint.pt", map_location="cpu", weights_only=False)["strategy"])
    # the run's own targets (key poses or dense chunks) and wordings, as recipes/fsail.py builds them
    stream = FSAILStream(suite, cfg.shots, seed=cfg.seed, horizon=make_targets(cfg),
                         memory_per_task=strategy.memory_per_task, access=strategy.access,
                         wordings=cfg.get("wordings", "instruction"))
    return strategy, stream


@torch.no_grad()
def stage2_losses(strategy, stream, batches: int = 4, batch_size: int = 256) -> dict[str, dict[str, float]]:
    from topic_rl.continual.trainer import batch_bc_loss, make_bc_loss
    from topic_rl.data.buffers import SessionPartition

    session = stream.session(0)
    policy, module = strategy.policy.eval(), strategy._task_policy().eval()
    out = {}
    for task in session.new_tasks:
        slot = strategy.slots[task.name]
        view = SessionPartition(0, {task.name: session.partition.task_buffer(task.name)})
        torch.manual_seed(slot)
        data = [view.sample(batch_size) for _ in range(batches)]

        def loss(m, data=data) -> float:
            return sum(batch_bc_loss(make_bc_loss(m), b).item() for b in data) / len(data)

        params = strategy.prompts.task_parameters(slot)
        trained = [p.detach().clone() for p in params]
        row = {}
        with strategy.w_base.to_module(policy):
            row["plain"] = loss(policy)
            row["prompts"] = loss(module)
            params[0].copy_(torch.randn_like(params[0]) * strategy.prompts.table.init_std)
            row["fresh"] = loss(module)
            for p, value in zip(params, trained):
                p.copy_(value)
        with strategy.graph.weights[slot].to_module(policy):  # its stage-2 node W_i
            row["own"] = loss(module)
        if strategy.sessions_done > 1 and not strategy.task_heads:
            with strategy.current.to_module(policy):
                row["shared"] = loss(module)
        out[task.name] = {k: round(v, 5) for k, v in row.items()}
        print(f"{task.name:18s} " + "  ".join(f"{k} {v:.4f}" for k, v in out[task.name].items()), flush=True)
    return out


def stage2_success(strategy, evaluator) -> dict[str, dict[str, float]]:
    """Success of every base task over ``evaluator``'s episodes (:func:`run_evaluator`), with
    its prompts and its own ``W_i`` (``own``) or ``W_base`` (``prompts``)."""
    base = [t for t in evaluator.suite.tasks if t.split == "base"]
    out = {}
    for label, own in (("own", True), ("prompts", False)):
        heads = [strategy.graph.weights[slot] if own and slot < len(base) else strategy.w_base
                 for slot in range(len(strategy.slot_weights))]
        if strategy.slot_templates:  # own templates: the base session's, as session 0 served them
            heads = [strategy._with_templates(w, strategy.slot_templates[0]) for w in heads]
        rates = evaluator.evaluate(strategy.policy_with(heads), base, identify=strategy.identify)
        out[label] = {name: round(float(r.mean()), 4) for name, r in rates.items()}
        print(f"success, {label}: {out[label]}", flush=True)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", type=Path, help="a tsp/topic run folder of recipes/fsail.py")
    parser.add_argument("--batches", type=int, default=4, help="batches of 256 per task")
    parser.add_argument("--episodes", type=int, default=0,
                        help="also roll out every base task under own and prompts (0: no rollouts)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    strategy, stream = load_run(args.run)
    losses = stage2_losses(strategy, stream, args.batches)

    def mean_ratio(key: str) -> float:
        return round(sum(r[key] / losses[t]["plain"] for t, r in losses.items()) / len(losses), 3)

    out = {"run": str(args.run), "describe": strategy.describe(), "losses": losses,
           "fresh_over_plain": mean_ratio("fresh"), "prompts_over_plain": mean_ratio("prompts"),
           "own_over_plain": mean_ratio("own")}
    if all("shared" in r for r in losses.values()):
        out["shared_over_plain"] = mean_ratio("shared")
    if args.episodes:
        out["success"] = stage2_success(strategy, run_evaluator(args.run, args.episodes))
    print(json.dumps(out))


if __name__ == "__main__":
    main()
