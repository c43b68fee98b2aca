"""Key frames per demo, and the key-pose executor replaying each demo's own key poses.

For every task of a suite with cached demos: the key frames of each demo (the task's rule),
then, from the demo's own seed, the demo's key poses sent one by one to
:class:`~topic_rl.envs.keypose_env.KeyPoseEnv` (open loop: no policy, no re-reading of the
scene), under the task's episode limit, ``success_once`` over every control step. What a
key-pose policy can reach at best with this executor; where it falls short, the executor
(or the key frames) is the limit, not the policy.

    python tools/bench_keyposes.py --suite envs/mini.yaml --demos 20

The last line is JSON: ``executor_success`` {task: rate}, ``keyframes_per_demo`` {task:
mean}, ``steps_ratio`` {task: replay control steps / demo steps}.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch
from tensordict import TensorDict

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import topic_rl  # noqa: E402,F401  (Vulkan before sapien)


def replay(env, poses: torch.Tensor, seed: int, extra_holds: int = 3) -> tuple[bool, int]:
    """Play ``poses`` from ``seed``; then hold the last one up to ``extra_holds`` more times."""
    td = env.reset(TensorDict({"episode_seed": torch.tensor(seed)}, []))
    success, steps = False, 0
    plan = list(poses) + [poses[-1]] * extra_holds
    for pose in plan:
        td["action"] = pose
        out = env.step(td)["next"]
        success |= bool(out["success"])
        steps += int(out["inner_steps"])
        if bool(out["done"]) or success:
            break
        td = out
    return success, steps


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", required=True)
    parser.add_argument("--tasks", nargs="*", help="only these tasks (default: every task with cached demos)")
    parser.add_argument("--demos", type=int, default=20, help="demos replayed per task (at most its count)")
    parser.add_argument("--cache", type=Path, default=None)
    args = parser.parse_args(argv)

    from topic_rl.data.buffers import ActionTargets
    from topic_rl.data.generate import demo_entry
    from topic_rl.data.keyposes import KeyframeConfig, episode_keyposes
    from topic_rl.data.store import DemoCacheError, episode_bounds, load_demos
    from topic_rl.envs import load_suite
    from topic_rl.envs.factory import make_env
    from topic_rl.envs.keypose_env import ExecutorConfig

    torch.set_num_threads(1)
    suite = load_suite(args.suite)
    tasks = [suite.task(t) for t in args.tasks] if args.tasks else list(suite.tasks)
    figures = {"executor_success": {}, "keyframes_per_demo": {}, "steps_ratio": {}}
    print("| task | rule | key frames per demo (min-max) | replay success | control steps, replay / demo |")
    print("| --- | --- | --- | --- | --- |")
    for task in tasks:
        try:
            demos = load_demos(demo_entry(task, args.cache))
        except DemoCacheError:
            if args.tasks:
                raise
            continue  # not generated: skipped unless asked for by name
        cfg = ActionTargets("keypose").keyframes
        cfg = KeyframeConfig(**{**cfg.__dict__, "rule": task.keyframes})
        env = make_env(task, suite, executor=ExecutorConfig())
        starts, lengths = episode_bounds(demos)
        n = min(args.demos, len(starts))
        counts, wins, replay_steps, demo_steps = [], 0, 0, 0
        t0 = time.time()
        try:
            for s, length in zip(starts[:n].tolist(), lengths[:n].tolist()):
                ep = demos[s : s + length]
                frames, poses = episode_keyposes(ep, cfg)
                counts.append(len(frames))
                ok, steps = replay(env, poses, int(ep["seed"][0]))
                wins += ok
                replay_steps += steps
                demo_steps += length
        finally:
            env.close()
        rate = wins / max(n, 1)
        figures["executor_success"][task.name] = round(rate, 4)
        figures["keyframes_per_demo"][task.name] = round(sum(counts) / max(n, 1), 2)
        figures["steps_ratio"][task.name] = round(replay_steps / max(demo_steps, 1), 3)
        print(f"| {task.name} | {task.keyframes} | {sum(counts) / max(n, 1):.1f} ({min(counts)}-{max(counts)}) | "
              f"{wins}/{n} | {replay_steps / max(demo_steps, 1):.2f} | ({time.time() - t0:.0f} s)")
    print(json.dumps(figures))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
