"""Replay sampling throughput: task-balanced batches of B transitions with H-step action chunks.

Uses a suite's real base-session demos from the cache when present (``--suite``), otherwise
synthetic demos of the same layout (say which in the output). Last line: JSON figures.

    python tools/bench_replay.py --suite envs/mini.yaml [--batch 256] [--horizon 8]
"""

from __future__ import annotations

import argparse
import json
import time

import torch
from tensordict import TensorDict

import topic_rl  # noqa: F401


def synthetic_demos(tasks: int, episodes: int, length: int) -> dict[str, TensorDict]:
    out = {}
    for i in range(tasks):
        n = episodes * length
        out[f"task{i}"] = TensorDict(
            {"observation": {"agent": {"qpos": torch.randn(n, 9), "qvel": torch.randn(n, 9)},
                             "extra": {"tcp_pose": torch.randn(n, 7), "obj_pose": torch.randn(n, 7)}},
             "action": torch.randn(n, 7),
             "episode": torch.arange(episodes).repeat_interleave(length)},
            batch_size=[n])
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--suite", default=None)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--horizon", type=int, default=8)
    parser.add_argument("--iters", type=int, default=300)
    args = parser.parse_args()
    torch.set_num_threads(1)

    from topic_rl.data.buffers import SessionReplayBuffers, build_session_buffers

    source = "synthetic (3 tasks x 100 episodes x 100 steps)"
    buffers = None
    if args.suite:
        from topic_rl.data.store import DemoCacheError
        from topic_rl.envs import load_suite

        suite = load_suite(args.suite)
        try:
            buffers = build_session_buffers(suite, shots=1, horizon=args.horizon)
            source = f"{suite.name} base session ({len(suite.base_tasks)} tasks, cached demos)"
        except DemoCacheError as err:
            print(f"no cached demos ({err}); using synthetic demos")
    if buffers is None:
        buffers = SessionReplayBuffers(horizon=args.horizon, seed=0)
        demos = synthetic_demos(3, 100, 100)
        buffers.add_session(0, demos, {name: i for i, name in enumerate(demos)})
    for _ in range(10):
        buffers.sample(0, args.batch)
    t0 = time.perf_counter()
    for _ in range(args.iters):
        batch = buffers.sample(0, args.batch)
        batch["action_chunk"]  # materialise the chunk the loss reads
    rate = args.iters / (time.perf_counter() - t0)
    print(f"{rate:.1f} batches/s of {args.batch} x H={args.horizon} from {source}")
    print(json.dumps({"source": source, "batch": args.batch, "horizon": args.horizon,
                      "batches_per_s": round(rate, 1),
                      "samples_per_s": round(rate * args.batch, 1)}))


if __name__ == "__main__":
    main()
