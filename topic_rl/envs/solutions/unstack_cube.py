"""Motion-planning demo solution for ``UnstackCube-v1`` (the task of
:mod:`topic_rl.envs.tasks.unstack_cube`).

Written in the style of ManiSkill3's Panda planner solutions (``mani_skill.examples.
motionplanning.panda.solutions``), so it plugs into the same demo pipeline: :func:`solve`
resets the env with ``seed``, plans screw motions with mplib and returns the last
``env.step`` result, or ``-1`` when a motion cannot be planned.

Phases: top-down grasp of cube A (searching a few yaws for a reachable one) -> lift clear of
cube B -> carry over the goal disc -> lower until A is a few mm above the table -> open ->
retreat straight up -> hold still until the env reports success (a few steps at most).

The env must use ``control_mode="pd_joint_pos"`` (or ``"pd_joint_pos_vel"``); demos are
recorded with ``obs_mode="none"``, ``render_mode="rgb_array"`` and ``sim_backend="cpu"``.
Importing this module imports :mod:`topic_rl.envs.tasks`, which registers the task (and, like
every module of this package, ``topic_rl.envs`` first, which configures Vulkan for sapien).

Example:
    >>> import gymnasium as gym
    >>> from topic_rl.envs.solutions.unstack_cube import solve  # registers UnstackCube-v1
    >>> env = gym.make("UnstackCube-v1", obs_mode="none", control_mode="pd_joint_pos",
    ...                render_mode="rgb_array", sim_backend="cpu")
    >>> res = solve(env, seed=0)  # doctest: +SKIP
    >>> res != -1 and bool(res[-1]["success"])  # doctest: +SKIP
    True
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import sapien
from mani_skill.examples.motionplanning.base_motionplanner.utils import (
    compute_grasp_info_by_obb,
    get_actor_obb,
)
from mani_skill.examples.motionplanning.panda.motionplanner import (
    PandaArmMotionPlanningSolver,
)
from transforms3d.euler import euler2quat

import topic_rl.envs.tasks  # noqa: F401  (registers UnstackCube-v1)
from topic_rl.envs.solutions._planning import make_arm_planner

FINGER_LENGTH = 0.025
#: TCP above cube A's centre at the grasp, so the fingertips stay clear of cube B's top.
GRASP_Z_OFFSET = 0.004
PRE_GRASP_BACKOFF = 0.05
LIFT_HEIGHT = 0.10
#: Height of A's bottom face above the table when the gripper opens.
RELEASE_CLEARANCE = 0.003
RETREAT_HEIGHT = 0.08
MAX_HOLD_STEPS = 10

StepResult = tuple[Any, Any, Any, Any, dict]


def _find_grasp_pose(planner: PandaArmMotionPlanningSolver, env: Any) -> sapien.Pose:
    """A top-down grasp of cube A whose yaw (0, +-90 deg) the screw planner can reach."""
    obb = get_actor_obb(env.cubeA)
    approaching = np.array([0.0, 0.0, -1.0])
    target_closing = env.agent.tcp.pose.to_transformation_matrix()[0, :3, 1].cpu().numpy()
    info = compute_grasp_info_by_obb(
        obb, approaching=approaching, target_closing=target_closing, depth=FINGER_LENGTH
    )
    center = env.cubeA.pose.sp.p + np.array([0.0, 0.0, GRASP_Z_OFFSET])
    grasp_pose = env.agent.build_grasp_pose(approaching, info["closing"], center)
    for angle in (0.0, np.pi / 2, -np.pi / 2):
        candidate = grasp_pose * sapien.Pose(q=euler2quat(0, 0, angle))
        if planner.move_to_pose_with_screw(candidate, dry_run=True) != -1:
            return candidate
    return grasp_pose


def _move(planner: PandaArmMotionPlanningSolver, pose: sapien.Pose) -> StepResult | int:
    """Screw motion to ``pose``; if mplib's screw integrator gives up, go in two halves, then RRT.

    mplib's ``plan_screw`` occasionally fails on a straight move whose halves both plan fine
    (the Jacobian walk stalls); splitting the move keeps the motion straight in nearly all of
    those cases, and RRT-Connect is the last resort.
    """
    res = planner.move_to_pose_with_screw(pose)
    if res != -1:
        return res
    tcp = planner.base_env.agent.tcp.pose.sp
    mid = sapien.Pose((tcp.p + pose.p) / 2, pose.q)
    if planner.move_to_pose_with_screw(mid, dry_run=True) != -1:
        planner.move_to_pose_with_screw(mid)
        res = planner.move_to_pose_with_screw(pose)
        if res != -1:
            return res
    return planner.move_to_pose_with_RRTConnect(pose)


def solve(
    env: gym.Env, seed: int | None = None, debug: bool = False, vis: bool = False
) -> StepResult | int:
    """Plan and execute one UnstackCube demo; the last step result, or -1 on planning failure."""
    env.reset(seed=seed)
    assert env.unwrapped.control_mode in ("pd_joint_pos", "pd_joint_pos_vel"), (
        env.unwrapped.control_mode
    )
    planner = make_arm_planner(env, debug=debug, vis=vis)
    base = env.unwrapped
    try:
        grasp_pose = _find_grasp_pose(planner, base)

        # reach above A, descend, grasp
        if _move(planner, grasp_pose * sapien.Pose([0, 0, -PRE_GRASP_BACKOFF])) == -1:
            return -1
        if _move(planner, grasp_pose) == -1:
            return -1
        planner.close_gripper()

        # lift A straight up, clear of B
        lift_pose = sapien.Pose([0, 0, LIFT_HEIGHT]) * grasp_pose
        if _move(planner, lift_pose) == -1:
            return -1

        # carry over the goal, correcting for where A actually sits in the hand
        goal = base.goal_pos.cpu().numpy()[0]
        offset = goal - base.cubeA.pose.p.cpu().numpy()[0]
        offset[2] = 0.0
        over_goal = sapien.Pose(lift_pose.p + offset, lift_pose.q)
        if _move(planner, over_goal) == -1:
            return -1

        # lower until A's bottom is just above the table
        drop = base.cubeA.pose.p.cpu().numpy()[0, 2] - (goal[2] + RELEASE_CLEARANCE)
        place_pose = sapien.Pose(over_goal.p - np.array([0, 0, drop]), over_goal.q)
        if _move(planner, place_pose) == -1:
            return -1
        res = planner.open_gripper()

        # retreat straight up, then hold until the arm and A have settled
        tcp = base.agent.tcp.pose.sp
        res = _move(planner, sapien.Pose(tcp.p + np.array([0, 0, RETREAT_HEIGHT]), place_pose.q))
        if res == -1:
            return -1
        for _ in range(MAX_HOLD_STEPS):
            if bool(res[-1]["success"].item()):
                break
            res = planner.open_gripper(t=1)
        return res
    finally:
        planner.close()
