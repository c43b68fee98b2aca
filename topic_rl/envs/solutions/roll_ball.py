"""Motion-planning solution for ManiSkill3 ``RollBall-v1`` (Panda).

Strategy: the ball starts between the robot and the far end of the table, and the goal lies
1.2-1.6 m beyond it, out of the arm's reach, so the ball has to be struck. The gripper is
closed and yawed so that the flat side faces of the two fingertips face the goal direction
``d`` (ball -> goal, in the table plane). The fingertips are placed just behind the ball at
the height of its centre, and a short, fast straight-line (screw) stroke along ``d`` hits the
ball through its centre, which sends it along ``d`` (heading error about 1 degree). The ball
then rolls at an almost constant speed (its only loss is a small angular damping), so the arm
holds still while it rolls into the goal (see below for where the demo ends).

The strike start is close to the robot base (0.25-0.42 m), where a straight-line approach
from the rest pose often runs into joint limits. The whole approach (hover above the start,
descend, stroke) is therefore planned before anything is executed, trying in turn: fingers
vertical, then fingers tilted back towards the robot (the wrist leans away from the base;
reachable almost everywhere, but the strike is less accurate), each for both fingertip yaws
and a few hover heights, using straight-line motions only
(:func:`~topic_rl.envs.solutions._planning.plan_screw`); and as a last resort RRTConnect
to the hover pose with the ball as an obstacle (the planner otherwise ignores the ball and a
sampled path can sweep through it).

RollBall-v1's success is momentary: the ball rolls on through the goal and off the table. The
demo therefore does not end on the first successful step but holds the arm still until the
ball is as close to the goal centre as it will get (the next step would take it further
away), still inside the goal. A replay whose ball runs a little faster or slower than the
planner's (e.g. after conversion to another controller) is then still in the goal at the
demo's last step, where the replay is judged; ending on the first successful step, a
slightly slower replayed ball had not yet arrived.

Control-mode conversion: ManiSkill 3.0.1's pd_joint_pos -> pd_ee_delta_pose converter
(``mani_skill.trajectory.utils.actions.conversion.from_pd_joint_pos_to_ee``) computes the
delta pose in the world frame, but ``pd_ee_delta_pose`` applies it in the robot base frame.
RollBall-v1's robot base is yawed by -90 degrees, so every horizontal correction is turned
by 90 degrees and the tracking diverges (no demo of any strategy that moves the hand
horizontally survives it). With the delta expressed in the base frame the conversion tracks
these demos to within 1 mm, and 16 of seeds 0..19 still succeed when replayed. Like every
module of this package, importing it imports ``topic_rl.envs`` first, which configures
Vulkan for sapien.
"""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np
import sapien
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.examples.motionplanning.panda.motionplanner import (
    PandaArmMotionPlanningSolver,
)

from topic_rl.envs.solutions._planning import (
    Plan,
    current_qpos,
    end_qpos,
    make_arm_planner,
    plan_screw,
)

FINGERTIP_HALF_DEPTH = 0.00875
"""Half the fingertip pad thickness along the hand x axis (panda_v2.urdf: 17.5 mm)."""
BACK_OFF = 0.04
"""Gap between fingertips and ball before the stroke (run-up distance)."""
FOLLOW_THROUGH = 0.06
"""How far past the ball's initial centre the stroke ends."""
HOVER_HEIGHTS = (0.1, 0.05, 0.15)
"""Heights above the strike start to approach from, tried in order."""
TILTS = (0.0, np.radians(30.0))
"""Backward tilts of the fingers from vertical, tried in order."""
BALL_CLEARANCE = 0.03
"""Extra radius of the ball obstacle given to RRTConnect."""
STRIKE_VEL_LIMIT = 2.0
"""Joint velocity limit (rad/s) used to time-parameterise the stroke."""
STRIKE_ACC_LIMIT = 15.0
"""Joint acceleration limit (rad/s^2) used to time-parameterise the stroke."""
MAX_ROLL_STEPS = 150
"""Steps to wait for the ball to reach the goal centre after the stroke."""


def _plan_rrt_around_ball(
    planner: PandaArmMotionPlanningSolver, pose: sapien.Pose, ball_p: np.ndarray, radius: float
) -> Plan | None:
    """RRTConnect from the current qpos to ``pose``, treating the ball as an obstacle."""
    rng = np.random.default_rng(0)
    dirs = rng.normal(size=(512, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    planner.planner.update_point_cloud(ball_p + dirs * radius)
    result = planner.planner.plan_qpos_to_pose(
        np.concatenate([pose.p, pose.q]),
        current_qpos(planner),
        time_step=planner.base_env.control_timestep,
        use_point_cloud=True,
        wrt_world=True,
    )
    return result if result["status"] == "Success" else None


def _plan_rest(
    planner: PandaArmMotionPlanningSolver, to_above: Plan, start: sapien.Pose, end: sapien.Pose
) -> list[Plan] | None:
    """Plan descend (hover -> start) and the fast stroke (start -> end) after ``to_above``."""
    to_start = plan_screw(planner, start, end_qpos(current_qpos(planner), to_above))
    if to_start is None:
        return None
    mp = planner.planner
    vel, acc = mp.joint_vel_limits, mp.joint_acc_limits
    mp.joint_vel_limits = np.full_like(vel, STRIKE_VEL_LIMIT)
    mp.joint_acc_limits = np.full_like(acc, STRIKE_ACC_LIMIT)
    try:
        stroke = plan_screw(planner, end, end_qpos(current_qpos(planner), to_start))
    finally:
        mp.joint_vel_limits, mp.joint_acc_limits = vel, acc
    if stroke is None:
        return None
    return [to_above, to_start, stroke]


def _strike_poses(
    base_env: BaseEnv, d: np.ndarray, tilt: float, flip: bool
) -> tuple[sapien.Pose, sapien.Pose, list[sapien.Pose]]:
    """Stroke start and end TCP poses, and hover poses above the start."""
    ball_p = base_env.ball.pose.sp.p
    r = base_env.ball_radius
    z = np.array([0.0, 0.0, 1.0])
    approaching = -z * np.cos(tilt) - d * np.sin(tilt)  # fingertips point down (and back)
    normal = d * np.cos(tilt) - z * np.sin(tilt)  # fingertip side-face normal, towards the ball
    closing = np.cross(approaching, normal)  # horizontal, perpendicular to d
    tcp_y = base_env.agent.tcp.pose.to_transformation_matrix()[0, :3, 1].cpu().numpy()
    if (closing @ tcp_y < 0) != flip:  # unflipped: the yaw nearer the current hand yaw
        closing = -closing
    center = np.r_[ball_p[:2], r]
    contact = center - normal * (r + FINGERTIP_HALF_DEPTH)  # TCP when the face touches the ball
    start = contact - d * BACK_OFF
    end = contact + d * (r + FINGERTIP_HALF_DEPTH + FOLLOW_THROUGH)

    def pose(p: np.ndarray) -> sapien.Pose:
        return base_env.agent.build_grasp_pose(approaching, closing, p)

    hovers = [pose(start + z * h) for h in HOVER_HEIGHTS]
    return pose(start), pose(end), hovers


def _plan_approach_and_stroke(planner: PandaArmMotionPlanningSolver) -> list[Plan] | None:
    """First complete plan (to hover, descend, stroke) among the candidate strikes."""
    base_env: BaseEnv = planner.base_env
    ball_p = base_env.ball.pose.sp.p
    goal_p = base_env.goal_region.pose.sp.p
    d = np.r_[goal_p[:2] - ball_p[:2], 0.0]
    d /= np.linalg.norm(d)
    candidates = [
        _strike_poses(base_env, d, tilt, flip)
        for tilt, flip in itertools.product(TILTS, (False, True))
    ]
    # Straight-line motions only.
    for start, end, hovers in candidates:
        for above in hovers:
            to_above = plan_screw(planner, above)
            if to_above is not None:
                plans = _plan_rest(planner, to_above, start, end)
                if plans is not None:
                    return plans
    # Last resort: a sampled path to the first hover pose that keeps clear of the ball.
    radius = base_env.ball_radius + BALL_CLEARANCE
    for start, end, hovers in candidates:
        to_above = _plan_rrt_around_ball(planner, hovers[0], ball_p, radius)
        if to_above is not None:
            plans = _plan_rest(planner, to_above, start, end)
            if plans is not None:
                return plans
    return None


def _wait_for_goal(planner: PandaArmMotionPlanningSolver, max_steps: int) -> Any:
    """Hold the arm still until the ball is in the goal region and as close to its centre as
    it will get (the next step would take it further away); return the last step tuple."""
    base_env: BaseEnv = planner.base_env
    qpos = planner.robot.get_qpos()[0, : len(planner.planner.joint_vel_limits)].cpu().numpy()
    if planner.control_mode == "pd_joint_pos":
        action = np.hstack([qpos, planner.gripper_state])
    else:  # pd_joint_pos_vel
        action = np.hstack([qpos, qpos * 0, planner.gripper_state])
    goal = base_env.goal_region.pose.sp.p[:2]
    dt = base_env.control_timestep
    res = None
    for _ in range(max_steps):
        res = planner.env.step(action)
        planner.elapsed_steps += 1
        if planner.vis:
            base_env.render_human()
        if bool(res[-1]["success"].item()):
            ball = base_env.ball.pose.sp.p[:2]
            vel = base_env.ball.linear_velocity.cpu().numpy()[0, :2]
            if np.linalg.norm(ball + vel * dt - goal) >= np.linalg.norm(ball - goal):
                break
    return res


def solve(env: Any, seed: int | None = None, debug: bool = False, vis: bool = False) -> Any:
    """Strike the ball towards the goal; return the last step tuple, or -1 if planning fails."""
    env.reset(seed=seed)
    planner = make_arm_planner(env, debug=debug, vis=vis)
    plans = _plan_approach_and_stroke(planner)
    if plans is None:
        print("RollBall: no approach and stroke could be planned")
        return -1

    planner.close_gripper()
    planner.render_wait()
    for plan in plans:  # the last one is the stroke
        planner.follow_path(plan)
    res = _wait_for_goal(planner, MAX_ROLL_STEPS)
    planner.close()
    return res
