"""Motion-planning solution for ManiSkill3 ``PokeCube-v1`` (Panda).

Strategy: the peg always lies flat along the world x axis and the cube sits ~0.1 m in front of
the peg's head (+x), with the goal 0.1 m further along +x. The gripper grasps the peg from
above, behind its middle, closing across its width; lifts it clear of the cube; carries it so
that the peg head is just behind the cube and level with the cube's centre in y; lowers it to
the table; and pushes straight along +x until the cube's centre reaches the goal. The peg's
pose relative to the tool centre point is measured after the grasp, so a small slip in the
grasp does not shift the poke. A few settling steps at the end let the arm come to rest
(success also requires a static robot).

Everything is planned with chained straight-line (screw) motions
(:func:`~topic_rl.envs.solutions._planning.plan_screw_chain`) before the arm moves, for a few
grasp points along the peg and both gripper yaws, since a far cube puts the push near the
arm's reach limit. Like every module of this package, importing it imports ``topic_rl.envs`` first,
which configures Vulkan for sapien.
"""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np
import sapien
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.examples.motionplanning.base_motionplanner.utils import (
    compute_grasp_info_by_obb,
    get_actor_obb,
)
from mani_skill.examples.motionplanning.panda.motionplanner import (
    PandaArmMotionPlanningSolver,
)

from topic_rl.envs.solutions._planning import (
    Plan,
    current_qpos,
    end_qpos,
    make_arm_planner,
    plan_screw_chain,
)

FINGER_LENGTH = 0.025
GRASP_OFFSETS_X = (-0.09, -0.06, -0.03)
"""Grasp points along the peg to try, relative to its centre (negative: towards the tail);
grasping near the tail keeps the arm out of its far, low reach limit during the push."""
LIFT_HEIGHT = 0.08
"""How far the peg is lifted off the table after the grasp."""
CARRY_HEIGHT = 0.03
"""The peg head's height above the push line when carried behind the cube: not the lift's, so
that a key-pose policy can tell "lifted" from "carried" by the tcp's height alone (the object
shift of training redraws where the cube lies from the peg, the other thing that tells them apart)."""
PUSH_HEIGHT = 0.008
"""Peg clearance above its resting height while pushing (avoids dragging on the table)."""
PRE_PUSH_GAP = 0.035
"""Gap between the peg head and the cube's centre-facing face before the push."""
SETTLE_STEPS = 10


def _tcp_target_for_head(head_target: sapien.Pose, tcp_to_head: sapien.Pose) -> sapien.Pose:
    """TCP pose that puts the peg head at ``head_target`` given the grasp transform."""
    return head_target * tcp_to_head.inv()


def _carry_and_push_poses(
    base_env: BaseEnv, tcp_pose: sapien.Pose, tcp_to_head: sapien.Pose
) -> list[sapien.Pose]:
    """TCP poses, from a grasp at ``tcp_pose``: lift, over the pre-push point, down to it, and
    the end of the push."""
    head_pose = tcp_pose * tcp_to_head
    cube_p = base_env.cube.pose.sp.p
    goal_p = base_env.goal_region.pose.sp.p
    half = base_env.cube_half_size
    push_z = base_env.peg_half_width + PUSH_HEIGHT
    start_head = np.array([cube_p[0] - half - PRE_PUSH_GAP, cube_p[1], push_z])
    end_head = np.array([goal_p[0] - half, cube_p[1], push_z])
    heads = [
        sapien.Pose(head_pose.p + np.array([0.0, 0.0, LIFT_HEIGHT]), head_pose.q),
        sapien.Pose(start_head + np.array([0.0, 0.0, CARRY_HEIGHT]), head_pose.q),
        sapien.Pose(start_head, head_pose.q),
        sapien.Pose(end_head, head_pose.q),
    ]
    return [_tcp_target_for_head(h, tcp_to_head) for h in heads]


def _plan_demo(
    planner: PandaArmMotionPlanningSolver,
) -> tuple[list[Plan], list[Plan]] | None:
    """First grasp candidate whose whole demo plans: (reach + grasp plans, carry + push plans).

    The carry and push are planned with the peg where it would be if the grasp did not move it.
    """
    base_env: BaseEnv = planner.base_env
    obb = get_actor_obb(base_env.peg)
    approaching = np.array([0.0, 0.0, -1.0])
    target_closing = base_env.agent.tcp.pose.to_transformation_matrix()[0, :3, 1].cpu().numpy()
    closing = compute_grasp_info_by_obb(
        obb, approaching=approaching, target_closing=target_closing, depth=FINGER_LENGTH
    )["closing"]
    peg_pose = base_env.peg.pose.sp
    head_pose = base_env.peg_head_pose.sp
    for offset, sign in itertools.product(GRASP_OFFSETS_X, (1.0, -1.0)):
        center = (peg_pose * sapien.Pose([offset, 0, 0])).p
        grasp = base_env.agent.build_grasp_pose(approaching, sign * closing, center)
        to_grasp = plan_screw_chain(planner, [grasp * sapien.Pose([0, 0, -0.05]), grasp])
        if to_grasp is None:
            continue
        poses = _carry_and_push_poses(base_env, grasp, grasp.inv() * head_pose)
        rest = plan_screw_chain(planner, poses, end_qpos(current_qpos(planner), to_grasp[-1]))
        if rest is not None:
            return to_grasp, rest
    return None


def solve(env: Any, seed: int | None = None, debug: bool = False, vis: bool = False) -> Any:
    """Grasp the peg and poke the cube into the goal; return the last step tuple or -1."""
    env.reset(seed=seed)
    base_env: BaseEnv = env.unwrapped
    planner = make_arm_planner(env, debug=debug, vis=vis)
    demo = _plan_demo(planner)
    if demo is None:
        print("PokeCube: no straight-line plan grasps the peg and pokes the cube")
        return -1
    to_grasp, rest = demo

    # Reach and grasp the peg.
    planner.render_wait()
    for plan in to_grasp:
        planner.follow_path(plan)
    planner.close_gripper()

    # Replan carry + push with the peg's pose in the hand as measured now; if that fails,
    # fall back to the plan made for the ideal grasp.
    tcp_pose = base_env.agent.tcp.pose.sp
    tcp_to_head = tcp_pose.inv() * base_env.peg_head_pose.sp
    plans = plan_screw_chain(planner, _carry_and_push_poses(base_env, tcp_pose, tcp_to_head))
    plans = plans or rest
    for plan in plans[:-1]:
        planner.follow_path(plan)
    res = planner.follow_path(plans[-1], refine_steps=SETTLE_STEPS)
    planner.close()
    return res
