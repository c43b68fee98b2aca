"""Where a base-session checkpoint's pick-and-place episodes fail: before or after the grasp.

For a task whose state has ``extra/is_grasped``, ``extra/obj_pose`` and ``extra/goal_pos``
(PickCube), each episode is the one ``Evaluator.run_episodes([seed])`` plays (the run's own
chunk execution settings, one env in this process: the recipe's batched evaluation can
drift from it, and a diffusion head draws other noise there) and is summarised: the step of
the first grasp, the object's highest lift, the closest the object came to the goal, and
success. Episodes
run on the first ``--episodes`` evaluation seeds and, with ``--train-seeds``, from the
initial states of the run's own training demos. Last line: JSON of the per-episode rows and
the counts.

    python tools/bench_pick_phases.py outputs/tune/mini_mlp --episodes 10 --train-seeds 10
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import torch

import topic_rl  # noqa: F401  (Vulkan before sapien)

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_exec_scheme import int_at_least  # noqa: E402

NEEDED = (("extra", "is_grasped"), ("extra", "obj_pose"), ("extra", "goal_pos"))


def episode_row(evaluator, policy, task, seed: int) -> dict:
    """One episode's grasp step, highest object lift, closest object-goal distance, success."""
    trace = []

    def record(td, env):
        obs = td["observation"]
        missing = [key for key in NEEDED if key not in obs.keys(True, True)]
        if missing:
            raise SystemExit(f"{task.name}: its observations have no {missing}; this tool needs a "
                             f"pick-and-place task with {list(NEEDED)} (e.g. PickCube)")
        obj = obs["extra", "obj_pose"][:3]
        trace.append((bool(obs["extra", "is_grasped"]), float(obj[2]),
                      float((obs["extra", "goal_pos"] - obj).norm())))

    success = evaluator.play_episode(policy, task, seed, record)
    grasped = [t for t, (g, _, _) in enumerate(trace) if g]
    return {"seed": seed, "success": success, "grasp_step": grasped[0] if grasped else None,
            "lift": max(z for _, z, _ in trace) - trace[0][1], "closest_to_goal": min(d for *_, d in trace),
            "steps": len(trace) - 1}


def summary(rows: list[dict]) -> dict:
    failed = [r for r in rows if not r["success"]]
    return {"episodes": len(rows), "success": sum(r["success"] for r in rows),
            "failed_never_grasped": sum(r["grasp_step"] is None for r in failed),
            "failed_after_grasp": sum(r["grasp_step"] is not None for r in failed)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", type=Path, help="a recipes/base.py run folder (with .hydra/ and policy.pt)")
    parser.add_argument("--task", default="PickCube", help="a base task with the entries above")
    parser.add_argument("--episodes", type=int_at_least(1), default=10, help="evaluation seeds")
    parser.add_argument("--train-seeds", type=int_at_least(0), default=0,
                        help="also this many episodes from the task's training-demo initial states")
    args = parser.parse_args()
    from utils import load_base_run

    from topic_rl.fsail.evaluator import EvalConfig, Evaluator

    torch.set_num_threads(1)
    cfg, suite, base, policy, trainer = load_base_run(args.run)
    names = [t.name for t in suite.base_tasks]
    if args.task not in names:
        raise SystemExit(f"--task: {args.task!r} is not a base task of {suite.path}; choose from {names}")
    task = suite.task(args.task)
    # results.json holds the settings the run was evaluated under (.hydra/ holds the last call's)
    results = args.run / "results.json"
    run_eval = json.loads(results.read_text())["config"]["eval"] if results.is_file() else dict(cfg.eval)
    settings = {k: v for k, v in run_eval.items() if k in EvalConfig.__dataclass_fields__}
    evaluator = Evaluator(suite, replace(EvalConfig(**settings), episodes=args.episodes, num_workers=1,
                                         video_dir=None, progress=False))
    if args.episodes > len(task.eval_seeds):
        raise SystemExit(f"--episodes: {args.episodes} is more than {task.name}'s "
                         f"{len(task.eval_seeds)} evaluation seeds")
    groups = {"eval": evaluator.seeds(task, 0),
              "train_seeds": base.task_buffer(task.name).episode_seeds()[: args.train_seeds]}
    out: dict = {"run": str(args.run), "task": task.name, "step": trainer.step}
    for group, seeds in groups.items():
        rows = []
        for seed in seeds:
            rows.append(episode_row(evaluator, policy, task, seed))
            print(group, json.dumps(rows[-1]), flush=True)
        if rows:
            out[group] = {**summary(rows), "rows": rows}
            print(group, {k: v for k, v in out[group].items() if k != "rows"}, flush=True)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
