"""One task learned from a few demos with the key-pose policy: from scratch, or as an FSAIL
session's plain fine-tuning does it, from a trained base session.

No continual method: the policy (the recipes' architecture and ``policy.action=keypose``) is
trained on the first ``--shots`` cached demos of one task (or, with ``--shot-seed``, the ones an
FSAIL run with that seed draws in the task's session) and evaluated from the task's
evaluation seeds. From scratch (the default) it measures what the key-pose head and executor
learn from that many demos by themselves; with ``--base-policy`` (a shared base session's
``policy.pt``, as ``recipes/fsail.py`` writes it under ``<out_root>/base/``) every weight
starts from the base session, as fine-tuning's session does: the diagonal of the accuracy
matrix for one task, without the rest of the run.

    python tools/bench_keypose_shots.py --suite envs/mini.yaml --task StackCube --shots 5
    python tools/bench_keypose_shots.py --suite envs/mini.yaml --task StackCube --shots 5 \
        --base-policy outputs/fsail/mini/base/seed0-<key>/policy.pt --lr 3e-4

The last line is JSON: ``success``, ``shots``, ``steps``, ``train_s``, ``eval_s``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch
from omegaconf import OmegaConf

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))

import topic_rl  # noqa: E402,F401  (Vulkan before sapien)
from topic_rl.modules.policy import WEIGHT_SCOPES, policy_weight_names  # noqa: E402


def policy_overrides(args) -> list[str]:
    """The recipe overrides the flags ask for (a flag left unset keeps the recipes' value)."""
    out = [f"seed={args.seed}"]
    for flag, key in (("obs_noise", "obs_noise"), ("positions", "positions")):
        if getattr(args, flag) is not None:
            out.append(f"policy.{key}={getattr(args, flag)}")
    if args.joint_velocities:
        out.append("policy.joint_velocities=true")
    if args.min_move == "null":
        out.append("policy.keypose_min_move=null")
    elif args.min_move is not None:
        out.append(f"policy.keypose_min_move=[{args.min_move[0]},{args.min_move[1]}]")
    return out + list(args.override)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", required=True)
    parser.add_argument("--task", required=True)
    parser.add_argument("--shots", type=int, default=1)
    parser.add_argument("--steps", type=int, default=300, help="BC steps")
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--obs-noise", type=float, default=None, help="policy.obs_noise (default: the recipes')")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--shot-seed", type=int, default=None,
                        help="draw the shots as an FSAIL run with this seed draws them in the task's "
                             "session (default: the first demos)")
    # the recipes' key-pose policy (recipes/config/fsail.yaml, policy.*) unless changed here
    parser.add_argument("--positions", default=None, choices=["world", "tcp"],
                        help="policy.positions (tcp: the scene seen from the gripper)")
    parser.add_argument("--joint-velocities", action="store_true",
                        help="policy.joint_velocities=true (the recipes' key-pose default reads them as zeros)")
    parser.add_argument("--min-move", type=float, nargs=2, default=None, metavar=("METRES", "RADIANS"),
                        help="policy.keypose_min_move: pass over candidates this close to the current tcp pose")
    parser.add_argument("--no-min-move", dest="min_move", action="store_const", const="null",
                        help="policy.keypose_min_move=null: never pass over a candidate")
    parser.add_argument("--override", action="append", default=[], metavar="KEY=VALUE",
                        help="any other recipe setting in Hydra's syntax, e.g. policy.keypose_anchors=true "
                             "(repeatable)")
    parser.add_argument("--object-shift", type=float, default=0.0,
                        help="each object's own random shift in training (metres; BCConfig.object_shift)")
    parser.add_argument("--gripper-weight", type=float, default=None,
                        help="a wrong gripper's cost in KeyPoseLoss (default: the recipes' "
                             "session.gripper_weight with --base-policy, as a session trains; 1 from scratch)")
    parser.add_argument("--weights", default="all", choices=WEIGHT_SCOPES,
                        help="which weights train (the rest stay frozen): all, as fine-tuning's session; "
                             "head, the W that TOPIC, TSP and S-Prompts train on the frozen encoder")
    parser.add_argument("--warmup", type=int, default=50, help="warm-up steps")
    parser.add_argument("--base-policy", default=None,
                        help="a base session's policy.pt (a grid's shared base, or recipes/base.py's "
                             "checkpoint; its recipe's default policy settings): start there")
    parser.add_argument("--wordings", default="instruction", choices=["instruction", "paraphrases"],
                        help="training samples worded by the instruction alone or by the suite's "
                             "paraphrases too (the recipes' default: paraphrases)")
    parser.add_argument("--save-policy", default=None,
                        help="write the trained policy's state_dict here (to trace its episodes)")
    parser.add_argument("--load-policy", default=None,
                        help="a state dict written by --save-policy: evaluate it instead of training "
                             "(inference settings such as --min-move may differ from its run's)")
    parser.add_argument("--refine-held", type=int, default=None,
                        help="the executor's refine_held: corrections of a held object's pose per key pose "
                             "(default: the executor's, 3)")
    args = parser.parse_args(argv)

    from utils import make_cfg_policy, make_targets, read_policy_file, saved_policy_config

    from topic_rl.continual.trainer import BCConfig, BCTrainer, fit_normalization
    from topic_rl.data.buffers import (
        SessionReplayBuffers,
        draw_shots,
        select_episodes,
        wording_ids,
    )
    from topic_rl.data.generate import demo_entry
    from topic_rl.data.store import load_demos
    from topic_rl.envs import load_suite
    from topic_rl.fsail.evaluator import EvalConfig, Evaluator
    from topic_rl.modules.keypose_head import set_session_frames
    from topic_rl.modules.text import FrozenTextEncoder

    torch.set_num_threads(1)
    suite = load_suite(args.suite)
    task = suite.task(args.task)
    if args.shot_seed is None:
        episodes = list(range(args.shots))
    else:  # the draw of the task's own session (base tasks: session 0)
        session = 1 + suite.incremental_tasks.index(task) if task.split == "incremental" else 0
        episodes = draw_shots(task.num_demos, args.shots, args.shot_seed, session)
    demos = select_episodes(load_demos(demo_entry(task)), episodes)
    saved = (read_policy_file(args.load_policy, "--load-policy") if args.load_policy
             else read_policy_file(args.base_policy, "--base-policy") if args.base_policy else None)
    cfg = saved_policy_config(saved, policy_overrides(args))
    if cfg.policy.action != "keypose":
        sys.exit(f"policy.action={cfg.policy.action}: this tool trains the key-pose policy")
    buffers = SessionReplayBuffers(make_targets(cfg), action_dim=suite.action_dim, seed=args.seed)
    part = buffers.add_session(0, {task.name: demos}, {task.name: wording_ids(task, args.wordings)},
                               keyframe_rules={task.name: task.keyframes})
    encoder = FrozenTextEncoder()
    policy = make_cfg_policy(cfg, suite, encoder)
    if saved is not None:  # the tokenizer takes the saved policy's registered entries with it
        policy.load_state_dict(saved["policy"])
    if args.base_policy and not args.load_policy:  # an incremental session of that base
        set_session_frames(policy, incremental=True)
        fit_normalization(policy, part, encoder, actions=False)
    elif not args.load_policy:
        fit_normalization(policy, part, encoder, actions=True)
    trained = set(policy_weight_names(policy, args.weights))
    for name, param in policy.named_parameters():
        param.requires_grad_(name in trained)
    gripper_weight = (args.gripper_weight if args.gripper_weight is not None
                      else cfg.session.gripper_weight if args.base_policy else BCConfig.gripper_weight)
    t0 = time.time()
    if not args.load_policy:
        BCTrainer(policy, BCConfig(steps=args.steps, batch_size=args.batch_size, lr=args.lr,
                                   warmup_steps=args.warmup, object_shift=args.object_shift,
                                   gripper_weight=gripper_weight, progress=False)).fit(part)
    train_s = time.time() - t0
    if args.save_policy and not args.load_policy:
        Path(args.save_policy).parent.mkdir(parents=True, exist_ok=True)
        torch.save({"policy": policy.state_dict(),
                    "fingerprint": {"policy": OmegaConf.to_container(cfg.policy, resolve=True), "seed": cfg.seed}},
                   args.save_policy)
    evaluator = Evaluator(suite, EvalConfig(episodes=args.episodes, repeats=1, num_workers=2, backend="serial",
                                            steps_per_chunk=1, temporal_ensemble=False, action="keypose",
                                            executor=None if args.refine_held is None else {"refine_held": args.refine_held},
                                            progress=False))
    t0 = time.time()
    success = evaluator.run_episodes(policy, task, evaluator.seeds(task, 0)).float().mean().item()
    out = {"task": task.name, "shots": args.shots, "steps": args.steps,
           "policy": OmegaConf.to_container(cfg.policy, resolve=True), "overrides": policy_overrides(args),
           "base_policy": bool(args.base_policy), "load_policy": bool(args.load_policy), "lr": args.lr, "object_shift": args.object_shift, "gripper_weight": gripper_weight, "weights": args.weights, "wordings": args.wordings,
           "refine_held": args.refine_held, "shot_seed": args.shot_seed, "demos": episodes, "seed": args.seed, "success": round(success, 4), "episodes": args.episodes, "train_s": round(train_s, 1),
           "eval_s": round(time.time() - t0, 1)}
    print(f"{task.name}: {args.shots} demos, {args.steps} steps: success {success:.2f} over {args.episodes} episodes")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
