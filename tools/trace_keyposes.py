"""Print a saved key-pose policy's evaluation episodes key pose by key pose.

For each episode (the ones ``Evaluator.run_episodes`` plays for the task's first evaluation
seeds): at every query, the tcp pose, an object's position and the direction of its x axis
(a peg's long axis), and the key pose the policy sent (position, quaternion wxyz, gripper).
The policy is the recipes' key-pose policy with the settings the file was trained under
(a ``tools/bench_keypose_shots.py --save-policy`` file, or a base session's ``policy.pt``),
``--override`` over them.

    python tools/bench_keypose_shots.py --suite envs/mini.yaml --task LiftPegUpright --shots 1 \\
        --shot-seed 0 --object-shift 0.15 --save-policy outputs/trace/peg.pt
    python tools/trace_keyposes.py --suite envs/mini.yaml --task LiftPegUpright \\
        --policy outputs/trace/peg.pt --object obj_pose --episodes 3 --decisions
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

import topic_rl  # noqa: F401  (Vulkan before sapien)

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))


def _fmt(v: torch.Tensor) -> str:
    return "[" + ",".join(f"{x:.3f}" for x in v.tolist()) + "]"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", required=True)
    parser.add_argument("--task", required=True)
    parser.add_argument("--policy", required=True,
                        help="a bench_keypose_shots.py --save-policy file or a base session's policy.pt")
    parser.add_argument("--object", default="obj_pose", help="the extra/<entry> whose pose is printed")
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--override", action="append", default=[], metavar="KEY=VALUE",
                        help="a recipe setting over the file's own, e.g. policy.keypose_min_move=null")
    parser.add_argument("--decisions", action="store_true",
                        help="also the head's most likely frame and template at each query, with their probabilities")
    args = parser.parse_args(argv)

    from utils import make_cfg_policy, read_policy_file, saved_policy_config

    from topic_rl.envs import load_suite
    from topic_rl.fsail.evaluator import EvalConfig, Evaluator
    from topic_rl.modules.keypose_head import set_session_frames
    from topic_rl.modules.text import FrozenTextEncoder
    from topic_rl.poses import quat_to_matrix

    torch.set_num_threads(1)
    suite = load_suite(args.suite)
    task = suite.task(args.task)
    saved = read_policy_file(args.policy, "--policy")
    cfg = saved_policy_config(saved, args.override)
    policy = make_cfg_policy(cfg, suite, FrozenTextEncoder())
    policy.load_state_dict(saved["policy"])
    set_session_frames(policy, incremental=task.split == "incremental")  # as the task's own session ran it
    evaluator = Evaluator(suite, EvalConfig(episodes=args.episodes, repeats=1, num_workers=1, backend="serial",
                                            steps_per_chunk=1, temporal_ensemble=False, action="keypose",
                                            progress=False))
    for seed in evaluator.seeds(task, 0):
        queries: list = []  # each TensorDict gets its "action" once the policy has acted on it
        success = evaluator.play_episode(policy, task, seed, on_step=lambda td, env, q=queries: q.append(td))
        print(f"seed {seed}: success {success}")
        for td in queries:
            extra = td["observation", "extra"]
            if args.object not in extra.keys():
                sys.exit(f"--object {args.object}: not in {task.name}'s observation (extra: {sorted(extra.keys())})")
            obj = extra[args.object]
            sent = td.get("action", None)
            print(f"  tcp {_fmt(extra['tcp_pose'])}  {args.object} {_fmt(obj[:3])} "
                  f"x-axis {_fmt(quat_to_matrix(obj[3:7])[:, 0])}  -> {'-' if sent is None else _fmt(sent)}")
            if args.decisions and sent is not None:
                print(f"      {_decision(policy, td)}")
    return 0


def _decision(policy, td) -> str:
    """The head's most likely frame (by name) and template for the first key pose, each with
    its probability, as the policy's distribution gives them at this query."""
    from tensordict.nn import TensorDictSequential

    from topic_rl.modules.keypose_head import frame_layout, toward_pairs

    head = policy.module[-1].module
    with torch.no_grad():
        out = TensorDictSequential(*list(policy.module)[:-1])(td.clone(False).unsqueeze(0))
        dist = head.distribution(out["features", "x"], out["features", "mask"], out["observation"],
                                 out.get(("obs_tokens", "names"), None))
    layout = frame_layout(td["observation"], head.max_entry_dim)
    names = ["world"] + [k[-1] + (f"[{j}]" if j >= 0 else "") for k, j in zip(layout.keys, layout.point)]
    names += [f"{k[-1]} (world axes)" for k, full in zip(layout.keys, layout.full_pose) if full]
    if head.toward_frames:
        names += [f"{layout.keys[a][-1]} facing {layout.keys[b][-1]}" for a, b in toward_pairs(layout)]
    offset_p = dist["offset_logp"][0, 0].exp()
    o = int(offset_p.argmax())
    frame_p = dist["frame_logp"][0, 0, :, o].exp()  # given the most likely template
    f = int(frame_p.argmax())
    return f"frame {names[f]} ({frame_p[f]:.2f} given the template), template {o} ({offset_p[o]:.2f})"


if __name__ == "__main__":
    raise SystemExit(main())
