"""How a base-session checkpoint's success depends on the way its actions are executed.

The policy predicts ``H`` actions per query. The recipes execute them with ACT's temporal
ensemble (queried every step, ``ensemble_decay`` m weighting the predictions for the step by
``exp(-m * i)``, i = 0 the oldest; m < 0 favours the newest) or with a receding horizon
(``steps_per_chunk`` actions per query). This evaluates one checkpoint of a ``recipes/base.py``
run under several schemes, on the same evaluation seeds (the first ``--episodes`` of the
suite's evaluation seeds; and, with ``--train-seeds``, from the initial states of its own
training demos), without retraining, on 2 workers in this process. Last line: JSON of the
success per scheme and task.

    python tools/bench_exec_scheme.py outputs/base/fsail15/h16_s8000 \
        --tasks PickCube PegInsertionSide --episodes 20 --schemes ens:0.01 ens:-0.2 rh:1 rh:4
    python tools/bench_exec_scheme.py outputs/base/fsail15/seed0 --schemes kp kp:refine_held=3

A diffusion head's DDIM steps per query can be set with ``--sample-steps``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

import topic_rl  # noqa: F401  (Vulkan before sapien)

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))


def parse_scheme(text: str) -> dict:
    """``ens:<m>`` (temporal ensemble with decay m), ``rh:<k>`` (k actions per query), or, for
    a key-pose run, ``kp`` (the executor's defaults) or ``kp:<field>=<value>[,...]``
    (:class:`~topic_rl.envs.keypose_env.ExecutorConfig` fields, e.g. ``kp:refine_held=3``)."""
    from dataclasses import fields

    from topic_rl.envs.keypose_env import ExecutorConfig

    kind, _, value = text.partition(":")
    try:
        if kind == "ens":
            return {"temporal_ensemble": True, "ensemble_decay": float(value)}
        if kind == "rh":
            return {"temporal_ensemble": False, "steps_per_chunk": int(value)}
        if kind == "kp":
            types = {f.name: f.type for f in fields(ExecutorConfig)}
            executor = {}
            for item in filter(None, value.split(",")):
                name, _, number = item.partition("=")
                if name not in types:
                    raise SystemExit(f"--schemes: {text!r}: {name!r} is not an executor field ({sorted(types)})")
                executor[name] = int(number) if types[name] in (int, "int") else float(number)
            try:
                ExecutorConfig(**executor)  # a bad value fails before anything runs
            except ValueError as err:
                raise SystemExit(f"--schemes: {text!r}: {err}") from None
            return {"action": "keypose", "temporal_ensemble": False, "steps_per_chunk": 1, "executor": executor}
    except ValueError:
        pass
    raise SystemExit(f"--schemes: {text!r} is not ens:<decay>, rh:<steps per query> or kp[:<executor "
                     "field>=<value>,...], e.g. ens:0.01 rh:4 kp:refine_held=3")


def int_at_least(low: int):
    """An argparse type: an integer of at least ``low``."""
    def parse(text: str) -> int:
        value = int(text)
        if value < low:
            raise argparse.ArgumentTypeError(f"must be at least {low}, got {value}")
        return value
    return parse


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", type=Path, help="a recipes/base.py run folder (with .hydra/ and policy.pt)")
    parser.add_argument("--tasks", nargs="+", default=None, help="base task names (default: all)")
    parser.add_argument("--episodes", type=int_at_least(1), default=10, help="evaluation episodes per task and scheme")
    parser.add_argument("--train-seeds", type=int_at_least(0), default=0,
                        help="also this many rollouts from the task's training-demo initial states")
    parser.add_argument("--schemes", nargs="+", default=["ens:0.01", "rh:4"])
    parser.add_argument("--sample-steps", type=int_at_least(1), default=None,
                        help="a diffusion head: DDIM steps per query (default: the run's own)")
    args = parser.parse_args()
    schemes = {text: parse_scheme(text) for text in args.schemes}
    from utils import load_base_run

    from topic_rl.fsail.evaluator import EvalConfig, Evaluator

    torch.set_num_threads(1)
    cfg, suite, base, policy, trainer = load_base_run(args.run)
    names = [t.name for t in suite.base_tasks]
    for name in args.tasks or []:
        if name not in names:
            raise SystemExit(f"--tasks: {name!r} is not a base task of {suite.path}; choose from {names}")
    horizon = cfg.policy.horizon
    if args.sample_steps is not None:
        from topic_rl.modules.heads import DiffusionChunkHead
        from topic_rl.modules.policy import action_head

        head = action_head(policy)
        if not isinstance(head, DiffusionChunkHead):
            raise SystemExit(f"--sample-steps: {args.run} has a {type(head).__name__}, not a diffusion head")
        if args.sample_steps > head.ddpm.num_steps:
            raise SystemExit(f"--sample-steps: {args.sample_steps} is more than the head's "
                             f"{head.ddpm.num_steps} noise levels")
        head.sample_steps = args.sample_steps
    keypose = cfg.policy.get("action", "dense") == "keypose"
    for text, scheme in schemes.items():  # checked now, not after the schemes before it ran
        if (scheme.get("action") == "keypose") != keypose:
            raise SystemExit(f"--schemes: {text!r} does not fit {args.run}'s policy.action="
                             f"{cfg.policy.get('action', 'dense')} (kp:... for key poses, ens:/rh: for dense)")
        if not 1 <= scheme.get("steps_per_chunk", 1) <= horizon:
            raise SystemExit(f"--schemes: {text!r} executes more actions per query than the "
                             f"policy's horizon {horizon} (or fewer than 1)")
    tasks = [t for t in suite.base_tasks if args.tasks is None or t.name in args.tasks]
    # the recipes' evaluation on 2 workers; the run's own eval settings play no part here
    evaluators = {text: Evaluator(suite, EvalConfig(episodes=args.episodes, repeats=1, num_workers=2,
                                                    backend="serial", progress=False, **scheme))
                  for text, scheme in schemes.items()}
    results: dict = {}
    for text, evaluator in evaluators.items():
        results[text] = {}
        for task in tasks:
            tic = time.perf_counter()
            row = {"eval": evaluator.run_episodes(policy, task, evaluator.seeds(task, 0)).float().mean().item()}
            if args.train_seeds:
                seeds = base.task_buffer(task.name).episode_seeds()[: args.train_seeds]
                row["train_seeds"] = evaluator.run_episodes(policy, task, seeds).float().mean().item()
            results[text][task.name] = row
            print(f"{text:10s} {task.name:18s} " + " ".join(f"{k} {v:.2f}" for k, v in row.items())
                  + f"  ({time.perf_counter() - tic:.0f} s)", flush=True)
    print(json.dumps({"run": str(args.run), "step": trainer.step, "episodes": args.episodes,
                      "sample_steps": args.sample_steps,
                      "train_seeds": args.train_seeds, "success": results}))


if __name__ == "__main__":
    main()
