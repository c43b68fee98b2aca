"""Evaluation throughput: env steps/s with the policy in the loop, on both cores.

Rolls the default policy (untrained: its episodes run to the time limit, so every episode
costs the same) out on one suite task through :class:`~topic_rl.fsail.evaluator.Evaluator`
with two workers, once with a process per worker (``backend=parallel``) and once with both
envs in this process (``backend=serial``), rounds alternating. Env start-up (creation and
first reset) is timed apart from stepping; steps/s counts env steps of all workers.
Last line: JSON figures.

    python tools/bench_eval.py [--suite envs/mini.yaml] [--task PushCube] [--episodes 10]

``--actions`` instead compares the two action spaces on the serial backend, rounds
alternating: dense chunks (4 actions per query, temporal ensembling off) against key poses
(one query per key pose, :class:`~topic_rl.envs.keypose_env.KeyPoseEnv`), both policies
untrained, so both run every episode to the time limit: env steps/s and episodes/s each, and
their ratio.

    python tools/bench_eval.py --actions --task PickCube --episodes 10

``--runs KEYPOSE_RUN DENSE_RUN`` makes the same comparison with trained policies: two
``recipes/base.py`` run folders (one with ``policy.action=keypose``, one with ``dense``), each
evaluated as its recipe evaluates it (the run's own ``eval`` settings, serial backend), so a
policy that succeeds early ends its episodes early; success is reported beside the rates.

    python tools/bench_eval.py --actions --task PickCube --episodes 10 \
        --runs outputs/base/mini/keypose outputs/base/mini/dense
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

import topic_rl  # noqa: F401


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--suite", default="envs/mini.yaml")
    parser.add_argument("--task", default="PushCube")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--temporal-ensemble", action=argparse.BooleanOptionalAction, default=True)
    parser.add_argument("--actions", action="store_true", help="key poses against dense chunks (serial)")
    parser.add_argument("--runs", nargs=2, default=None, metavar=("KEYPOSE_RUN", "DENSE_RUN"),
                        help="with --actions: trained policies, from two recipes/base.py run folders")
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.actions:
        return compare_actions(args)

    from topic_rl.envs import load_suite
    from topic_rl.envs.factory import make_env
    from topic_rl.fsail.evaluator import EvalConfig, Evaluator
    from topic_rl.modules.policy import make_policy
    from topic_rl.modules.text import FrozenTextEncoder

    suite = load_suite(args.suite)
    task = suite.task(args.task)
    env = make_env(task, suite)
    obs = env.reset()
    env.close()
    torch.manual_seed(0)
    policy = make_policy(suite.instructions, FrozenTextEncoder(), obs["observation"].keys(True, True),
                         action_dim=suite.action_dim).eval()

    batch = torch.stack([obs, obs]).clone()
    with torch.no_grad():
        for _ in range(5):
            policy(batch.clone(False))
        t0 = time.perf_counter()
        for _ in range(50):
            policy(batch.clone(False))
    forward_ms = (time.perf_counter() - t0) / 50 * 1e3

    seeds = list(range(task.eval_seed, task.eval_seed + args.episodes))
    rates: dict[str, list[float]] = {"parallel": [], "serial": []}
    startup: dict[str, list[float]] = {"parallel": [], "serial": []}
    for _ in range(args.rounds):
        for backend in rates:
            evaluator = Evaluator(suite, EvalConfig(num_workers=2, backend=backend, progress=False,
                                                    temporal_ensemble=args.temporal_ensemble,
                                                    steps_per_chunk=4))
            t0 = time.perf_counter()
            evaluator.run_episodes(policy, task, seeds)
            total = time.perf_counter() - t0
            rates[backend].append(evaluator.steps / (total - evaluator.startup_s))
            startup[backend].append(evaluator.startup_s)
    out = {
        "task": task.name,
        "episodes": args.episodes,
        "temporal_ensemble": args.temporal_ensemble,
        "policy_forward_ms_batch2": round(forward_ms, 2),
        "steps_per_s_parallel": round(statistics.median(rates["parallel"]), 1),
        "steps_per_s_serial": round(statistics.median(rates["serial"]), 1),
        "startup_s_parallel": round(statistics.median(startup["parallel"]), 2),
        "startup_s_serial": round(statistics.median(startup["serial"]), 2),
        "parallel_over_serial": round(statistics.median(rates["parallel"]) / statistics.median(rates["serial"]), 3),
    }
    print(json.dumps(out))


def compare_actions(args) -> None:
    from topic_rl.envs import load_suite
    from topic_rl.envs.factory import make_env
    from topic_rl.fsail.evaluator import EvalConfig, Evaluator
    from topic_rl.modules.policy import make_policy
    from topic_rl.modules.text import FrozenTextEncoder

    policies, configs = {}, {}
    if args.runs:
        import dataclasses
        import sys
        from pathlib import Path

        sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))
        from utils import load_base_run, make_eval_config

        for run in args.runs:
            cfg, suite, _, policy, _ = load_base_run(Path(run))
            action = cfg.policy.get("action", "dense")
            if action in policies:
                raise SystemExit(f"--runs: both folders hold a {action} policy; pass one keypose and one dense run")
            policies[action] = policy.eval()
            configs[action] = dataclasses.replace(make_eval_config(cfg), num_workers=2, backend="serial",
                                                  progress=False)
        task = suite.task(args.task)
    else:
        suite = load_suite(args.suite)
        task = suite.task(args.task)
        env = make_env(task, suite)
        keys = env.reset()["observation"].keys(True, True)
        env.close()
        encoder = FrozenTextEncoder()
        for action, horizon, stride in (("dense", 16, 4), ("keypose", 1, 1)):
            torch.manual_seed(0)
            policies[action] = make_policy(suite.instructions, encoder, keys, action_dim=suite.action_dim,
                                           horizon=horizon, action=action).eval()
            configs[action] = EvalConfig(num_workers=2, backend="serial", progress=False, temporal_ensemble=False,
                                         steps_per_chunk=stride, action=action)
    seeds = list(range(task.eval_seed, task.eval_seed + args.episodes))
    steps = {a: [] for a in policies}
    episodes = {a: [] for a in policies}
    success = {a: [] for a in policies}
    for _ in range(args.rounds):
        for action, policy in policies.items():
            evaluator = Evaluator(suite, configs[action])
            t0 = time.perf_counter()
            success[action].append(evaluator.run_episodes(policy, task, seeds).float().mean().item())
            total = time.perf_counter() - t0 - evaluator.startup_s
            steps[action].append(evaluator.steps / total)
            episodes[action].append(len(seeds) / total)
    med = {a: statistics.median(v) for a, v in steps.items()}
    out = {"task": task.name, "episodes": args.episodes, "trained": bool(args.runs),
           **{f"success_{a}": round(statistics.mean(v), 3) for a, v in success.items()},
           **{f"steps_per_s_{a}": round(v, 1) for a, v in med.items()},
           **{f"episodes_per_s_{a}": round(statistics.median(v), 3) for a, v in episodes.items()},
           "keypose_over_dense_steps_ratio": round(med["keypose"] / med["dense"], 3),
           "keypose_over_dense_episodes_ratio": round(statistics.median(episodes["keypose"])
                                                      / statistics.median(episodes["dense"]), 3)}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
