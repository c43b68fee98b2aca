"""The FSAIL grid on local worker processes against the same grid run job after job.

Runs ``recipes/grid.py`` twice back to back with the same settings, into two output folders:
once with Hydra's basic launcher (sequential) and once with ``hydra/launcher=local`` (joblib,
``--workers`` processes). Reports both wall times (set-up of each process included) and
whether every job's accuracy matrix (every repeat) is the same in both. Last line: JSON.

    python tools/bench_grid_workers.py [--suite mini] [--methods finetune,topic] [-- <grid overrides>]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def run_grid(out: Path, args, extra: list[str]) -> float:
    cmd = [sys.executable, "recipes/grid.py", f"suite={args.suite}", f"out_root={out}",
           f"method={args.methods}", f"shots={args.shots}", "seed=0", "logger.backend=csv", *args.overrides, *extra]
    tic = time.perf_counter()
    proc = subprocess.run(cmd, cwd=REPO, env={**os.environ, "TQDM_DISABLE": "1"}, capture_output=True, text=True)
    wall = time.perf_counter() - tic
    if proc.returncode:
        sys.exit(f"{' '.join(cmd)} failed:\n{proc.stderr[-3000:]}")
    return wall


def matrices(out: Path) -> dict:
    return {str(p.relative_to(out)): json.loads(p.read_text())["acc_per_repeat"]
            for p in sorted(out.glob("*/*shot/seed*/results.json"))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suite", default="mini")
    parser.add_argument("--methods", default="finetune,topic")
    parser.add_argument("--shots", default="1")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", default="outputs/bench_grid_workers")
    parser.add_argument("overrides", nargs="*", help="more grid overrides, e.g. train.steps=300")
    args = parser.parse_args()
    root = Path(args.out)
    if root.exists() and any(root.iterdir()):
        sys.exit(f"{root}: not empty; both grids must train from nothing (remove it or pass --out)")
    sequential = run_grid(root / "sequential", args, [])
    workers = run_grid(root / "workers", args, ["hydra/launcher=local", f"hydra.launcher.n_jobs={args.workers}"])
    a, b = matrices(root / "sequential"), matrices(root / "workers")
    print(json.dumps({"suite": args.suite, "methods": args.methods, "shots": args.shots, "workers": args.workers,
                      "overrides": args.overrides, "jobs": len(a), "sequential_s": round(sequential, 1),
                      "workers_s": round(workers, 1), "workers_over_sequential_time_ratio": round(workers / sequential, 3),
                      "same_matrices": a == b and len(a) > 0}))


if __name__ == "__main__":
    main()
