"""Print a suite's FSAIL sessions, for each shot count, as the replay buffers see them.

    python tools/session_summary.py --suite envs/mini.yaml [--horizon 8]
"""

from __future__ import annotations

import argparse
import sys

import topic_rl  # noqa: F401


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--suite", required=True)
    parser.add_argument("--horizon", type=int, default=8)
    args = parser.parse_args()

    from topic_rl.data.buffers import build_session_buffers
    from topic_rl.data.store import DemoCacheError
    from topic_rl.envs import load_suite

    suite = load_suite(args.suite)
    for shots in suite.shots:
        try:
            buffers = build_session_buffers(suite, shots=shots, horizon=args.horizon)
        except DemoCacheError as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        print(f"\n{suite.name}, {shots}-shot: sessions as partitions of the replay buffer")
        print("| session | tasks | demos | transitions |")
        print("| --- | --- | --- | --- |")
        for s in buffers.sessions:
            part = buffers.partition(s)
            eps = part.num_episodes()
            print(f"| {s} | {', '.join(part.task_names)} | {sum(eps.values())} | {len(part)} |")
        batch = buffers.sample(0, 256)
        print(f"session-0 batch: {tuple(batch.batch_size)} (tasks x samples), action_chunk "
              f"{tuple(batch['action_chunk'].shape)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
