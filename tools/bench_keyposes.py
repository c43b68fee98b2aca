"""Key frames per demo, and the key-pose executor replaying each demo's own key poses.

For every task of a suite with cached demos: the key frames of each demo (the task's rule),
then, from the demo's own seed, the demo's key poses sent one by one to
:class:`~topic_rl.envs.keypose_env.KeyPoseEnv` (open loop: no policy, no re-reading of the
scene), under the task's episode limit, ``success_once`` over every control step. What a
key-pose policy can reach at best with this executor; where it falls short, the executor
(or the key frames) is the limit, not the policy.

A second replay closes the loop on the held object: after the grasp, each key pose is
turned into the tcp pose that puts the object, as it now sits in the hand, at its demo pose
(what the head's object anchor does at every query), and the executor's ``refine_held``
(``--refine``) re-reads the object after arrival and corrects the tcp by the object's error.
Insertions need it: the object is never held exactly as in the demo.

    python tools/bench_keyposes.py --suite envs/mini.yaml --demos 20

The last line is JSON: ``executor_success`` {task: rate} (open loop),
``executor_success_closed_loop``, ``keyframes_per_demo`` {task: mean}, ``steps_ratio`` {task:
open-loop replay control steps / demo steps; a replay that never succeeds counts every step
of its episode limit}.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from pathlib import Path

import torch
from tensordict import TensorDict

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import topic_rl  # noqa: E402,F401  (Vulkan before sapien)


def replay(env, poses: torch.Tensor, seed: int, held: list | None = None) -> tuple[bool, int]:
    """Play ``poses`` from ``seed``; then hold the last one until the episode ends, as a policy
    that keeps predicting it does (a struck ball needs its time to roll into the goal).

    ``held`` (closed loop on the held object): per key pose ``None`` (send it as it is) or
    ``(entry key, the object's demo pose there)``: the tcp target sent is then where the tcp
    must be for the object, *as it now sits in the hand*, to reach its demo pose; an env whose
    executor has ``refine_held`` re-reads the object after arrival and corrects."""
    from topic_rl.poses import pose_inv, pose_mul

    td = env.reset(TensorDict({"episode_seed": torch.tensor(seed)}, []))
    success, steps = False, 0
    plan = [(p, None if held is None else held[i]) for i, p in enumerate(poses)]
    for k in itertools.count():
        pose, hold = plan[min(k, len(plan) - 1)]
        action = pose
        if hold is not None:
            key, demo_obj = hold
            obs = td["observation"]
            tcp, obj = obs["extra", "tcp_pose"], obs.get(key)
            action = torch.cat([pose_mul(pose_mul(demo_obj, pose_inv(obj)), tcp), pose[7:]])
        td["action"] = action
        out = env.step(td)["next"]
        success |= bool(out["success"])
        steps += int(out["inner_steps"])
        if bool(out["done"]) or success:
            return success, steps
        td = out
    raise AssertionError("unreachable")


def held_objects(ep, frames: list[int]) -> list:
    """Per key frame, ``(entry, the object's demo pose there)`` for the object the fingers hold
    on arriving there in the demo (the executor's rule: the finger joints closed on something,
    the full-pose object entry nearest the tcp), ``None`` where nothing is held: PushCube's
    fingers closed on nothing do not count, nor does a grasp's own key frame (the fingers close
    after it). The executor decides the same when the key pose is sent, after the previous one's
    gripper change."""
    from topic_rl.modules.keypose_head import QPOS, TCP_FRAME, frame_layout
    from topic_rl.poses import nearest_held

    layout = frame_layout(ep["observation"][:1], max_entry_dim=32)
    objects = [k for k, full in zip(layout.keys, layout.full_pose) if full and k != TCP_FRAME]
    obs = lambda i: ep["observation"][i] if i < len(ep) else ep["next", "observation"][len(ep) - 1]  # noqa: E731
    out = []
    for frame in frames:
        sent = obs(frame)
        if not objects:
            out.append(None)
            continue
        positions = torch.stack([sent.get(k)[:3] for k in objects]).float()
        tcp = sent.get(TCP_FRAME)[:3].float()
        held, which = nearest_held(positions, tcp, sent.get(QPOS).float())
        if not bool(held):
            out.append(None)
            continue
        k = objects[int(which)]
        out.append((k, sent.get(k).float()))
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", required=True)
    parser.add_argument("--tasks", nargs="*", help="only these tasks (default: every task with cached demos)")
    parser.add_argument("--demos", type=int, default=20, help="demos replayed per task (at most its count)")
    parser.add_argument("--cache", type=Path, default=None)
    parser.add_argument("--refine", type=int, default=3,
                        help="closed loop on the held object: the executor's refine_held, corrections per key "
                             "pose (0: that column is skipped)")
    parser.add_argument("--motion", default="straight", choices=["straight", "screw"],
                        help="how the executor reaches a key pose (ExecutorConfig.motion; a task's own "
                             "executor settings in the suite file win)")
    parser.add_argument("--refine-aim", default="target", choices=["target", "tcp"],
                        help="what the closed loop's corrections move (ExecutorConfig.refine_aim; the suite's win)")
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
    figures = {"executor_success": {}, "executor_success_closed_loop": {}, "keyframes_per_demo": {},
               "steps_ratio": {}}
    print("| task | rule | key frames per demo (min-max) | replay success, open loop | closed loop on the held "
          "object | control steps, open-loop replay / demo |")
    print("| --- | --- | --- | --- | --- | --- |")
    for task in tasks:
        try:
            demos = load_demos(demo_entry(task, args.cache))
        except DemoCacheError:
            if args.tasks:
                raise
            continue  # not generated: skipped unless asked for by name
        cfg = ActionTargets("keypose").keyframes
        cfg = KeyframeConfig(**{**cfg.__dict__, "rule": task.keyframes})
        env = make_env(task, suite, executor=ExecutorConfig(refine_held=0, motion=args.motion))  # open loop
        closed_env = (make_env(task, suite, executor=ExecutorConfig(refine_held=args.refine, motion=args.motion,
                                                               refine_aim=args.refine_aim))
                      if args.refine else None)
        starts, lengths = episode_bounds(demos)
        n = min(args.demos, len(starts))
        counts, wins, closed, replay_steps, demo_steps = [], 0, 0, 0, 0
        t0 = time.time()
        try:
            for s, length in zip(starts[:n].tolist(), lengths[:n].tolist()):
                ep = demos[s : s + length]
                frames, poses = episode_keyposes(ep, cfg)
                counts.append(len(frames))
                ok, steps = replay(env, poses, int(ep["seed"][0]))
                wins += ok
                if args.refine:
                    closed += replay(closed_env, poses, int(ep["seed"][0]), held=held_objects(ep, frames))[0]
                replay_steps += steps
                demo_steps += length
        finally:
            env.close()
            if closed_env is not None:
                closed_env.close()
        rate = wins / max(n, 1)
        figures["executor_success"][task.name] = round(rate, 4)
        figures["executor_success_closed_loop"][task.name] = round(closed / max(n, 1), 4) if args.refine else None
        figures["keyframes_per_demo"][task.name] = round(sum(counts) / max(n, 1), 2)
        figures["steps_ratio"][task.name] = round(replay_steps / max(demo_steps, 1), 3)
        print(f"| {task.name} | {task.keyframes} | {sum(counts) / max(n, 1):.1f} ({min(counts)}-{max(counts)}) | "
              f"{wins}/{n} | {f'{closed}/{n}' if args.refine else '-'} | {replay_steps / max(demo_steps, 1):.2f} | "
              f"({time.time() - t0:.0f} s)")
    print(json.dumps(figures))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
