"""Motion-planning solution for ManiSkill3 ``DrawTriangle-v1`` (Panda with a stick).

Strategy: the task draws a dot under the stick tip on every control step in which the tip is
within a few millimetres of the canvas, and succeeds once every reference point of the goal
triangle has a dot near it *and* no dot lies off the triangle. So the tip hovers above the
first vertex, drops onto the canvas there, traces the three edges with straight-line (screw)
motions at a constant height just above the canvas surface, and returns to the first vertex.
The whole drawing is planned before the arm moves; if a straight-line plan hits a joint limit,
another start vertex, drawing direction or stick yaw (the stick is symmetric) is tried.

ManiSkill's shipped solution builds ``PandaStickMotionPlanningSolver``, whose ``__init__``
forwards ``visualize_target_grasp_pose`` to ``BaseMotionPlanningSolver.__init__``, which has
no such parameter (hence "takes from 2 to 8 positional arguments but 9 were given"). This
module uses the corrected :class:`~topic_rl.envs.solutions._planning.PandaStickSolver`, a
small subclass of ``BaseMotionPlanningSolver`` that passes the arguments correctly and uses
the base class' gripper-less ``follow_path`` (the stick has a 7-D ``pd_joint_pos`` action).

The task places one dot per control step and has ``MAX_DOTS = 300`` dots, so an episode can
never run past 300 steps (stepping further raises ``IndexError``); this plan takes 140-185.
Like every module of this package, importing it imports ``topic_rl.envs`` first, which
configures Vulkan for sapien.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import sapien
from mani_skill.envs.sapien_env import BaseEnv
from transforms3d.euler import euler2quat

from topic_rl.envs.solutions._planning import PandaStickSolver, plan_screw_chain

HOVER_HEIGHT = 0.05
"""Height of the stick tip above the canvas when moving to the first vertex (no dots)."""
DRAW_CLEARANCE = 0.002
"""Tip height above the canvas surface while drawing (dots appear below 8 mm)."""
YAWS = (0.0, np.pi / 2, -np.pi / 2, np.pi)
"""Stick yaws about its own axis to try, relative to the rest pose."""


def _candidate_strokes(corners: list[np.ndarray], rot: np.ndarray) -> list[list[sapien.Pose]]:
    """Pose sequences (hover, touch down, three edges) for every start vertex, drawing
    direction and stick yaw (the stick is symmetric about its axis); the default first."""
    candidates = []
    for yaw in YAWS:
        q = (sapien.Pose(q=rot) * sapien.Pose(q=euler2quat(0, 0, yaw))).q
        for first in range(3):
            for step in (1, -1):
                order = [corners[(first + step * k) % 3] for k in range(4)]
                poses = [sapien.Pose(p=order[0] + np.array([0, 0, HOVER_HEIGHT]), q=q)]
                poses += [sapien.Pose(p=c, q=q) for c in order]
                candidates.append(poses)
    return candidates


def solve(env: Any, seed: int | None = None, debug: bool = False, vis: bool = False) -> Any:
    """Draw the goal triangle; return the last step tuple, or -1 if planning fails."""
    env.reset(seed=seed)
    base_env: BaseEnv = env.unwrapped
    planner = PandaStickSolver(
        env,
        debug=debug,
        vis=vis,
        base_pose=base_env.agent.robot.pose,
        print_env_info=False,
    )
    rot = base_env.agent.tcp.pose.sp.q  # the stick points straight down at rest
    draw_z = base_env.CANVAS_THICKNESS + DRAW_CLEARANCE
    vertices = base_env.vertices[0].cpu().numpy().astype(np.float64)  # (3, 3)
    corners = [np.array([v[0], v[1], draw_z]) for v in vertices]

    # Plan the whole drawing before moving, so that a failed plan leaves no stray dots.
    for poses in _candidate_strokes(corners, rot):
        plans = plan_screw_chain(planner, poses)
        if plans is not None:
            break
    else:
        print("DrawTriangle: no straight-line plan traces the triangle")
        return -1
    planner.render_wait()
    for plan in plans:
        res = planner.follow_path(plan)
    planner.close()
    return res
