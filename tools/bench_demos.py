"""Demo generation: wall time, demos/s and per-task planner success / conversion yield.

Generates a suite's whole demo pool into a fresh cache folder (so nothing is reused) with
``--workers`` tasks in parallel. Last line: JSON figures.

    python tools/bench_demos.py --suite envs/fsail15.yaml [--workers 2] [--cache /tmp/x]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

import topic_rl  # noqa: F401


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--suite", default="envs/fsail15.yaml")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--cache", type=Path, default=None,
                        help="cache root to fill (default: a new temporary folder)")
    args = parser.parse_args()

    from topic_rl.data.generate import format_reports, generate_suite
    from topic_rl.envs import load_suite

    suite = load_suite(args.suite)
    root = args.cache or Path(tempfile.mkdtemp(prefix="topic_rl_bench_demos_"))
    t0 = time.perf_counter()
    reports = generate_suite(suite, root, workers=args.workers)
    wall = time.perf_counter() - t0
    print(format_reports(reports))
    demos = sum(r.kept for r in reports if not r.cached)
    print(json.dumps({
        "suite": suite.name, "workers": args.workers, "cache": str(root),
        "wall_s": round(wall, 1), "demos": demos, "demos_per_s": round(demos / wall, 3),
        "reused_from_cache": [r.task for r in reports if r.cached],
        "tasks": {r.task: {k: v for k, v in asdict(r).items() if k not in ("task", "key")}
                  for r in reports},
    }))


if __name__ == "__main__":
    main()
