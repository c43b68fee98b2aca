"""Motion-planning solution for ManiSkill3 ``DrawSVG-v1`` (Panda with a stick).

Strategy: the task puts one dot under the stick tip on every control step in which the tip is
within a few millimetres of the canvas, and succeeds once every point of the goal outline has
a dot near it and no dot lies off the outline (both within 10 cm). So the tip hovers over the
first outline point, drops onto the canvas there and traces the outline at a constant height
just above the canvas; where the outline is discontinuous (an SVG with several sub-paths) it
lifts, hovers over the next stroke and drops again. (The task keeps only the end point of each
line segment, so the first segment of every stroke after the first is not drawn; its end
point is.)

The task has ink for 500 control steps only: ``MAX_DOTS`` is 1000 but ``dots_dist`` has 500
columns, and a dot is placed on every step, so stepping past step 500 raises ``IndexError``
in ``success_check`` (the registered ``max_episode_steps`` is 500 as well). Moving point by
point with ``move_to_pose_with_screw`` (ManiSkill's approach) stops the arm at each of the 27
outline points and takes too long. Here each *piece* of the motion (approach and touch-down;
one stroke; lift, hover and touch-down between strokes) is planned as a chain of
straight-line (screw) plans through its points
(:func:`~topic_rl.envs.solutions._planning.plan_screw_chain`), points closer than
:data:`MIN_GAP` to the previous one are skipped, and the chained joint paths are
re-parameterised in time *as one path* with TOPP-RA, so the arm only slows down at corners and stops only where a piece ends.
The whole drawing is planned before the arm moves (a failed plan leaves no stray dots),
trying another stick yaw if a plan hits a joint limit. The default outline takes 290-320
steps (seeds 0-19; see :data:`MAX_EPISODE_STEPS`).

ManiSkill's shipped solution builds ``PandaStickMotionPlanningSolver`` with an argument its
base class does not take; this module uses the corrected
:class:`~topic_rl.envs.solutions._planning.PandaStickSolver`. Like every module of this
package, importing it imports ``topic_rl.envs`` first, which configures Vulkan for sapien.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import sapien
from mani_skill.envs.sapien_env import BaseEnv
from transforms3d.euler import euler2quat

from topic_rl.envs.solutions._planning import PandaStickSolver, plan_screw_chain
from topic_rl.envs.solutions.draw_triangle import DRAW_CLEARANCE, HOVER_HEIGHT, YAWS

MAX_EPISODE_STEPS = 500
"""Episode limit to make the env with: the task cannot run past 500 steps (see above)."""
JOINT_VEL_SCALE = 2.0
"""Planner joint velocity limits (rad/s; mplib's default is 1)."""
JOINT_ACC_SCALE = 4.0
"""Planner joint acceleration limits (rad/s^2; mplib's default is 1)."""
MIN_GAP = 0.005
"""Outline points closer than this (m) to the previously kept point are skipped."""
SCREW_QPOS_STEPS = (0.02, 0.023, 0.017)
"""Joint-space steps (rad) of the straight-line plans, small so their joint paths stay
straight. mplib's ``plan_screw`` fails spuriously when its last step happens to be shorter
than 1e-4, so a failed plan is retried with the next step size (see
:func:`~topic_rl.envs.solutions._planning.plan_screw`)."""
SCREW_TIME_STEP = 0.005
"""Sampling time of the straight-line plans: dense samples for the joint-path spline."""
PATH_MIN_SPACING = 2e-3
"""Chained joint-path samples closer than this (rad) to the previous kept one are dropped."""


def _keep_spread(points: np.ndarray, min_gap: float) -> list[np.ndarray]:
    """``points`` without those closer than ``min_gap`` (xy) to the previously kept one; the
    last point is always kept (in place of a kept point too close to it)."""
    kept = [0]
    for i in range(1, len(points)):
        if np.linalg.norm(points[i, :2] - points[kept[-1], :2]) >= min_gap:
            kept.append(i)
    last = len(points) - 1
    if kept[-1] != last:
        if len(kept) > 1:
            kept.pop()
        kept.append(last)
    return [points[i] for i in kept]


def _pieces(base_env: BaseEnv, q: np.ndarray) -> list[list[sapien.Pose]]:
    """Cartesian pose sequences, each followed without stopping: approach and touch-down, one
    per stroke, and one per lift/hover/touch-down between strokes."""
    draw_z = base_env.CANVAS_THICKNESS + DRAW_CLEARANCE
    points = base_env.points[0].cpu().numpy().astype(np.float64).copy()
    points[:, 2] = draw_z
    # ``disconts`` holds i where line i+1 does not start where line i ends; the points are
    # [start of line 0, end of line 0, end of line 1, ...], so a stroke ends at point i+1.
    ends = [] if getattr(base_env, "continuous", True) else [int(i) + 1 for i in base_env.disconts]
    bounds = [0, *ends, len(points) - 1]
    strokes = [
        points[a : b + 1] if a == 0 else points[a + 1 : b + 1]
        for a, b in zip(bounds[:-1], bounds[1:])
    ]
    strokes = [_keep_spread(s, MIN_GAP) for s in strokes if len(s) > 0]
    lift = np.array([0.0, 0.0, HOVER_HEIGHT])

    def pose(p: np.ndarray) -> sapien.Pose:
        return sapien.Pose(p=p, q=q)

    pieces = [[pose(strokes[0][0] + lift), pose(strokes[0][0])]]
    for k, stroke in enumerate(strokes):
        if k > 0:
            prev_end = strokes[k - 1][-1]
            pieces.append([pose(prev_end + lift), pose(stroke[0] + lift), pose(stroke[0])])
        if len(stroke) > 1:
            pieces.append([pose(p) for p in stroke[1:]])
    return pieces


def _plan_piece(
    planner: PandaStickSolver, poses: list[sapien.Pose], qpos: np.ndarray
) -> np.ndarray | None:
    """Joint positions (one row per control step) through ``poses`` from ``qpos``: chained
    straight-line plans, re-timed as one path; ``None`` if a straight-line plan fails."""
    plans = plan_screw_chain(
        planner, poses, qpos, qpos_steps=SCREW_QPOS_STEPS, time_step=SCREW_TIME_STEP
    )
    if plans is None:
        return None
    paths = [plan["position"] for plan in plans if len(plan["position"]) > 0]
    samples = np.concatenate([qpos[None], *paths])
    kept = [samples[0]]
    for sample in samples[1:]:
        if np.linalg.norm(sample - kept[-1]) >= PATH_MIN_SPACING:
            kept.append(sample)
    if len(kept) > 1:
        kept[-1] = samples[-1]  # end exactly where the last plan ends
    if len(kept) < 2:
        return np.zeros((0, len(qpos)))
    dt = planner.base_env.control_timestep
    _, positions, _, _, _ = planner.planner.TOPP(np.stack(kept), dt)
    if len(positions) < 2:  # shorter than a control step
        return samples[-1:]
    return positions[1:]  # the first sample is the start


def _plan_drawing(planner: PandaStickSolver, base_env: BaseEnv) -> np.ndarray | None:
    """Joint positions for the whole drawing, trying the stick yaws in turn; ``None`` if none
    can be planned with straight-line motions."""
    rot = base_env.agent.tcp.pose.sp.q  # the stick points straight down at rest
    start = planner.robot.get_qpos().cpu().numpy()[0].astype(np.float64)
    for yaw in YAWS:
        q = (sapien.Pose(q=rot) * sapien.Pose(q=euler2quat(0, 0, yaw))).q
        qpos, trajectory = start.copy(), []
        for poses in _pieces(base_env, q):
            positions = _plan_piece(planner, poses, qpos)
            if positions is None:
                break
            if len(positions) > 0:
                trajectory.append(positions)
                qpos = positions[-1].copy()
        else:
            return np.concatenate(trajectory) if trajectory else np.zeros((0, len(start)))
    return None


def solve(env: Any, seed: int | None = None, debug: bool = False, vis: bool = False) -> Any:
    """Draw the goal outline; return the last step tuple, or -1 if planning fails."""
    env.reset(seed=seed)
    base_env: BaseEnv = env.unwrapped
    planner = PandaStickSolver(
        env,
        debug=debug,
        vis=vis,
        base_pose=base_env.agent.robot.pose,
        print_env_info=False,
        joint_vel_limits=JOINT_VEL_SCALE,
        joint_acc_limits=JOINT_ACC_SCALE,
    )
    trajectory = _plan_drawing(planner, base_env)
    if trajectory is None or len(trajectory) == 0:
        print("DrawSVG: no straight-line plan traces the outline")
        return -1
    planner.render_wait()
    res = planner.follow_path({"position": trajectory})
    planner.close()
    return res
