"""Where a base-session checkpoint's episodes fail, phase by phase, on three kinds of task.

Each episode is the one ``Evaluator.run_episodes([seed])`` plays (the run's own chunk
execution settings, one env in this process: the recipe's batched evaluation can drift from
it, and a diffusion head draws other noise there) and is summarised by the task's phases:

- ``PickCube``: the step of the first grasp, the object's highest lift, the closest the
  object came to the goal (success: 2.5 cm).
- ``PegInsertionSide``: the first grasp of the peg, the closest the peg's head came to the
  hole's axis (the larger of its two lateral offsets; success needs it inside the hole's
  radius, the peg's half width plus ``clearance``), and the deepest the head reached while
  inside that radius, with its offset and the peg's tilt to the hole's axis there. Depths
  are in the hole's frame: the box's entrance face is at minus the peg's half length
  (85-125 mm), success is past -15 mm.
- ``PlugCharger``: the first grasp of the charger, its closest distance to the goal pose
  (success: 5 mm with an angle under 0.2 rad), and at that step the angle and the
  charger's position in the goal's frame (along the prongs, and off that axis).

Lengths are in millimetres. Episodes run on the first ``--episodes`` evaluation seeds and,
with ``--train-seeds``, from the initial states of the run's own training demos. Last line:
JSON of the per-episode rows and the counts.

    python tools/bench_failure_phases.py outputs/tune/mini_mlp --episodes 10 --train-seeds 10
    python tools/bench_failure_phases.py outputs/tune/precise_mlp_s6000 --task PegInsertionSide
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import replace
from pathlib import Path

import torch

import topic_rl  # noqa: F401  (Vulkan before sapien)

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_exec_scheme import int_at_least  # noqa: E402

PICK_ENTRIES = (("extra", "is_grasped"), ("extra", "obj_pose"), ("extra", "goal_pos"))


def _grasping(env, actor) -> bool:
    return bool(env.base_env.agent.is_grasping(actor)[0])


def pick_step(td, env) -> dict:
    """PickCube, from the observation: grasped, object height, object-goal distance."""
    obs = td["observation"]
    missing = [key for key in PICK_ENTRIES if key not in obs.keys(True, True)]
    if missing:
        raise SystemExit(f"the observations have no {missing}: the PickCube phases need {list(PICK_ENTRIES)}")
    obj = obs["extra", "obj_pose"][:3]
    return {"grasped": bool(obs["extra", "is_grasped"]), "z": float(obj[2]),
            "to_goal": float((obs["extra", "goal_pos"] - obj).norm())}


def pick_summary(trace: list[dict]) -> dict:
    return {"lift_mm": 1000 * (max(s["z"] for s in trace) - trace[0]["z"]),
            "closest_to_goal_mm": 1000 * min(s["to_goal"] for s in trace)}


def peg_step(td, env) -> dict:
    """PegInsertionSide, from the task's own state: the peg head and axis in the hole's frame."""
    base = env.base_env
    head = base.evaluate()["peg_head_pos_at_hole"][0]
    # the peg's own x axis in the hole's frame (x: the insertion direction)
    axis_x = (base.box_hole_pose.inv() * base.peg.pose).to_transformation_matrix()[0, 0, 0]
    radius = float(base.box_hole_radii[0])
    # the box is as deep as the peg is long: its entrance face is at minus the peg's half length
    return {"grasped": _grasping(env, base.peg), "depth": float(head[0]),
            "lateral": float(head[1:].abs().max()), "radius": radius,
            "clearance": radius - float(base.peg_half_sizes[0, 1]),
            "entrance": -float(base.peg_half_sizes[0, 0]),
            "tilt_deg": math.degrees(math.acos(max(-1.0, min(1.0, float(axis_x)))))}


def peg_summary(trace: list[dict]) -> dict:
    radius = trace[0]["radius"]
    in_radius = [s for s in trace if s["lateral"] <= radius]
    deepest = max(in_radius, key=lambda s: s["depth"]) if in_radius else None
    return {"hole_radius_mm": 1000 * radius, "clearance_mm": 1000 * trace[0]["clearance"],
            "entrance_mm": 1000 * trace[0]["entrance"],
            "closest_lateral_mm": 1000 * min(s["lateral"] for s in trace),
            # the deepest the head got while inside the hole's radius, and how it sat there
            "deepest_in_radius_mm": 1000 * deepest["depth"] if deepest else None,
            "lateral_there_mm": 1000 * deepest["lateral"] if deepest else None,
            "tilt_there_deg": deepest["tilt_deg"] if deepest else None}


def plug_step(td, env) -> dict:
    """PlugCharger, from the task's own state: distance and angle to the goal pose, and the
    charger's position in the goal's frame (x: the prongs' direction; 0 when plugged in)."""
    base = env.base_env
    info = base.evaluate()
    rel = (base.goal_pose.inv() * base.charger.pose).p[0]
    return {"grasped": _grasping(env, base.charger), "dist": float(info["obj_to_goal_dist"][0]),
            "angle": float(info["obj_to_goal_angle"][0]), "axial": float(rel[0]),
            "off_axis": float(rel[1:].norm())}


def plug_summary(trace: list[dict]) -> dict:
    closest = min(trace, key=lambda s: s["dist"])
    return {"closest_to_goal_mm": 1000 * closest["dist"], "angle_at_closest": closest["angle"],
            "axial_at_closest_mm": 1000 * closest["axial"],
            "off_axis_at_closest_mm": 1000 * closest["off_axis"]}


# env_id -> (what one step records, what the episode reports from those records)
PHASES = {
    "PickCube-v1": (pick_step, pick_summary),
    "PegInsertionSide-v1": (peg_step, peg_summary),
    "PegInsertionSideGoal-v1": (peg_step, peg_summary),  # fsail15's: the same task, its goal observed
    "PlugCharger-v1": (plug_step, plug_summary),
}


def episode_row(evaluator, policy, task, seed: int) -> dict:
    """One episode: the step of the first grasp, the task's phase summary, success."""
    step_fn, summary_fn = PHASES[task.env_id]
    trace: list[dict] = []
    success = evaluator.play_episode(policy, task, seed, lambda td, env: trace.append(step_fn(td, env)))
    grasped = [t for t, s in enumerate(trace) if s["grasped"]]
    return {"seed": seed, "success": success, "grasp_step": grasped[0] if grasped else None,
            **{k: round(v, 3) if isinstance(v, float) else v for k, v in summary_fn(trace).items()},
            "steps": len(trace) - 1}


def summary(rows: list[dict]) -> dict:
    failed = [r for r in rows if not r["success"]]
    return {"episodes": len(rows), "success": sum(r["success"] for r in rows),
            "failed_never_grasped": sum(r["grasp_step"] is None for r in failed),
            "failed_after_grasp": sum(r["grasp_step"] is not None for r in failed)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", type=Path, help="a recipes/base.py run folder (with .hydra/ and policy.pt)")
    parser.add_argument("--task", default="PickCube", help="a base task of the run's suite")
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
    if task.env_id not in PHASES:
        raise SystemExit(f"--task: {task.name} ({task.env_id}) has no phases here; "
                         f"this tool knows {sorted(PHASES)}")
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
