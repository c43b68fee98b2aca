"""The diagonal of the accuracy matrix: each incremental task learned in its own session from a
shared base session, over shot counts and shot draws (``tools/bench_keypose_shots.py`` per run).

Each (task, shots, draw) is one ``bench_keypose_shots.py`` run (``--shot-seed`` = the draw: the
demos an FSAIL run with that seed draws in the task's session), ``--jobs`` at a time in their
own processes. Every run's last JSON line is kept in ``--out`` (written whole, then renamed), so
an interrupted benchmark resumes with the runs it lacks; a run that fails stops it with its log's
name. Arguments after ``--`` go to every run.

    python tools/bench_diagonal.py --suite envs/fsail15.yaml --base-policy outputs/base/fsail15/kp2000_turns/policy.pt \\
        --out outputs/diag/turns -- --lr 3e-4 --warmup 20 --episodes 20 --object-shift 0.15

Last line: JSON ``{"shots": {"1": {"mean", "draw_means", "tasks": {task: [per draw]}}, ...}}``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

TOOL = Path(__file__).resolve().parent / "bench_keypose_shots.py"


def summarize(runs: list[dict], tasks: list[str], shots: list[int], draws: list[int]) -> dict:
    """Per shot count: each task's success per draw, the mean over tasks and draws, and each
    draw's mean over tasks.

    Example:
        >>> runs = [{"task": t, "shots": 1, "shot_seed": d, "success": s}
        ...         for t, d, s in [("A", 0, 1.0), ("A", 1, 0.5), ("B", 0, 0.0), ("B", 1, 0.5)]]
        >>> summarize(runs, ["A", "B"], [1], [0, 1])["1"]
        {'mean': 0.5, 'draw_means': [0.5, 0.5], 'tasks': {'A': [1.0, 0.5], 'B': [0.0, 0.5]}}
    """
    found = {(r["task"], r["shots"], r["shot_seed"]): r["success"] for r in runs}
    out = {}
    for n in shots:
        table = {t: [found[(t, n, d)] for d in draws] for t in tasks}
        draw_means = [round(sum(table[t][i] for t in tasks) / len(tasks), 4) for i in range(len(draws))]
        out[str(n)] = {"mean": round(sum(draw_means) / len(draw_means), 4), "draw_means": draw_means,
                       "tasks": table}
    return out


def run_one(task: str, shots: int, draw: int, args, extra: list[str]) -> dict:
    out = args.out / f"{task}_{shots}shot_draw{draw}.json"
    if out.is_file():
        return json.loads(out.read_text())
    log = out.with_suffix(".log")
    cmd = [sys.executable, str(TOOL), "--suite", args.suite, "--task", task, "--shots", str(shots),
           "--shot-seed", str(draw), "--base-policy", args.base_policy, *extra]
    with open(log, "w") as f:
        done = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT)
    lines = log.read_text().strip().splitlines()
    if done.returncode or not lines or not lines[-1].startswith("{"):
        raise SystemExit(f"{task}, {shots} shots, draw {draw} failed (exit {done.returncode}): see {log}")
    result = json.loads(lines[-1])
    tmp = out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result))
    os.replace(tmp, out)
    return result


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[: argv.index("--")] if "--" in argv else argv
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", required=True)
    parser.add_argument("--base-policy", required=True, help="the shared base session's policy.pt")
    parser.add_argument("--out", type=Path, required=True, help="folder of the runs' results and logs")
    parser.add_argument("--tasks", nargs="*", default=None, help="default: the suite's incremental tasks")
    parser.add_argument("--shots", type=int, nargs="+", default=[1, 5])
    parser.add_argument("--draws", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--jobs", type=int, default=2, help="runs at a time (each uses one thread)")
    args = parser.parse_args(argv)
    if not Path(args.base_policy).is_file():
        sys.exit(f"--base-policy {args.base_policy}: no such file; pass a base session's policy.pt")
    from topic_rl.envs.suite import load_suite

    suite = load_suite(args.suite)
    tasks = args.tasks or [t.name for t in suite.incremental_tasks]
    unknown = sorted(set(tasks) - {t.name for t in suite.tasks})
    if unknown:
        sys.exit(f"--tasks {unknown}: not tasks of {args.suite}")
    args.out.mkdir(parents=True, exist_ok=True)
    combos = [(t, n, d) for n in args.shots for d in args.draws for t in tasks]
    with ThreadPoolExecutor(args.jobs) as pool:
        runs = list(pool.map(lambda c: run_one(*c, args, extra), combos))
    result = summarize(runs, tasks, args.shots, args.draws)
    for n, row in result.items():
        print(f"{n} shot(s): mean {row['mean']:.2f} (draws {row['draw_means']}): "
              + ", ".join(f"{t} {v}" for t, v in row["tasks"].items()))
    print(json.dumps({"suite": suite.name, "shots": result}))
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    raise SystemExit(main())
