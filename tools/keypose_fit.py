"""How a saved key-pose base policy fits its own training samples, task by task.

For a ``recipes/base.py`` run folder: on up to ``--samples`` training samples per base task
(the observations the policy is queried from), the share whose predicted key pose is within
2 cm / 0.2 rad of the demo's with the right gripper command, the median position and angle
errors, the gripper's accuracy, and where the choice goes: the share of the offset choice's
probability on templates no demo seeded, and the share of picks that anchor on an object
rather than the tcp (at the demos' start and later). A policy that fails a task it fits
here does not execute or generalise; one that does not fit it has not learned it.

    python tools/keypose_fit.py outputs/base/fsail15/keypose_held64 [--tasks PushCube,PullCube]

Last line: JSON {task: {fit, pos_cm, angle, gripper, unseeded_mass, object_anchor}}.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

import topic_rl  # noqa: F401  (Vulkan before sapien)

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", help="a recipes/base.py output folder (policy.pt, .hydra/config.yaml)")
    parser.add_argument("--tasks", default=None, help="comma-separated base tasks (default: all)")
    parser.add_argument("--samples", type=int, default=300)
    args = parser.parse_args(argv)
    torch.set_num_threads(2)

    from utils import load_base_run

    from topic_rl.modules.keypose_head import KeyPoseHead, joint_logp, pose_distance
    from topic_rl.modules.policy import action_head
    from topic_rl.objectives.keypose import KeyPoseLoss

    _, _, base, policy, trainer = load_base_run(Path(args.run))
    if trainer.step == 0:
        sys.exit(f"{args.run}: its checkpoint holds no trained steps")
    head = action_head(policy)
    if not isinstance(head, KeyPoseHead):
        sys.exit(f"{args.run}: not a key-pose policy (policy.action=keypose)")
    policy.eval()
    loss = KeyPoseLoss(policy)
    loss.eval()
    tasks = args.tasks.split(",") if args.tasks else list(base.task_names)
    unknown = sorted(set(tasks) - set(base.task_names))
    if unknown:
        sys.exit(f"--tasks {unknown}: not base tasks of this run ({list(base.task_names)})")
    used = getattr(head, "template_used", None)
    generator = torch.Generator().manual_seed(0)
    out = {}
    for task in tasks:
        td = base.task_buffer(task)[:]
        td = td[torch.randperm(len(td), generator=generator)[: args.samples]]
        with torch.no_grad():
            x = loss.front(td.clone(False))
            dist = head.distribution(*(x.get(k) for k in loss.head_in_keys))
            pred = head.predict(dist)[..., 0, :]
            joint = joint_logp(dist)[:, 0]  # [N, A, F1, P]
            best = joint.flatten(1).argmax(-1)
        target = td["action_chunk"][:, 0].float()
        dpos, dang = pose_distance(pred[:, :7], target[:, :7])
        grip = (pred[:, 7] > 0) == (target[:, 7] > 0)
        on_object = (best // (joint.shape[-2] * joint.shape[-1])) != 0  # anchor 0 is the tcp
        start = td["step"] == 0
        row = {"fit": ((dpos < 0.02) & (dang < 0.2) & grip).float().mean().item(),
               "pos_cm": 100 * dpos.median().item(), "angle": dang.median().item(),
               "gripper": grip.float().mean().item(),
               "object_anchor": {"start": round(on_object[start].float().mean().item(), 3) if start.any() else None,
                                 "later": round(on_object[~start].float().mean().item(), 3)}}
        if used is not None and used.any():
            row["unseeded_mass"] = dist["offset_logp"][:, 0].exp()[:, ~used].sum(-1).mean().item()
        out[task] = {k: (round(v, 3) if isinstance(v, float) else v) for k, v in row.items()}
        print(f"{task:18s} fit {row['fit']:.2f}  pos {row['pos_cm']:.1f} cm  angle {row['angle']:.2f}  "
              f"gripper {row['gripper']:.2f}  unseeded {row.get('unseeded_mass', float('nan')):.2f}  "
              f"object anchor start/later {row['object_anchor']['start']} / {row['object_anchor']['later']:.2f}")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
