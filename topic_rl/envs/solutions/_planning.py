"""Planning helpers shared by the motion-planning demo solutions of this package.

- :func:`make_arm_planner` and :class:`PandaStickSolver` build the ManiSkill motion-planning
  solver for the Panda arm and for the gripper-less ``panda_stick`` robot (the latter fixes
  ManiSkill's ``PandaStickMotionPlanningSolver``, see the class).
- :func:`plan_screw` plans one straight-line (screw) motion with mplib's ``plan_screw``
  without moving the robot, optionally retrying with other joint-space step sizes.
- :func:`plan_screw_chain` chains straight-line plans through a list of poses, each starting
  where the previous one ends, so that a whole demo can be planned before the arm moves.

Plans are mplib result dicts (``"status"``, ``"position"``, ``"velocity"``, ...); joint
configurations (``qpos``) are full robot configurations (arm, and fingers where the robot
has them), of which a plan's ``"position"`` rows cover the arm part.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import sapien
from mani_skill.examples.motionplanning.base_motionplanner.motionplanner import (
    BaseMotionPlanningSolver,
)
from mani_skill.examples.motionplanning.panda.motionplanner import (
    PandaArmMotionPlanningSolver,
)

Plan = dict[str, Any]
"""An mplib plan: ``"status"`` and, on success, ``"position"`` (one row per time step) etc."""


class PandaStickSolver(BaseMotionPlanningSolver):
    """Planner for the gripper-less ``panda_stick`` robot (fixed ManiSkill stick solver).

    ManiSkill's ``PandaStickMotionPlanningSolver.__init__`` forwards
    ``visualize_target_grasp_pose`` to ``BaseMotionPlanningSolver.__init__``, which has no
    such parameter (hence "takes from 2 to 8 positional arguments but 9 were given"). This
    subclass passes the arguments correctly and uses the base class' gripper-less
    ``follow_path`` (the stick has a 7-D ``pd_joint_pos`` action).
    """

    MOVE_GROUP = "panda_hand_tcp"

    def __init__(
        self,
        env: Any,
        debug: bool = False,
        vis: bool = False,
        base_pose: Any = None,
        print_env_info: bool = False,
        joint_vel_limits: float = 0.9,
        joint_acc_limits: float = 0.9,
    ) -> None:
        super().__init__(
            env,
            debug=debug,
            vis=vis,
            base_pose=base_pose,
            print_env_info=print_env_info,
            joint_vel_limits=joint_vel_limits,
            joint_acc_limits=joint_acc_limits,
        )


def make_arm_planner(
    env: Any, debug: bool = False, vis: bool = False
) -> PandaArmMotionPlanningSolver:
    """ManiSkill's Panda arm planner for ``env`` (just reset), as ManiSkill's solutions build it."""
    return PandaArmMotionPlanningSolver(
        env,
        debug=debug,
        vis=vis,
        base_pose=env.unwrapped.agent.robot.pose,
        visualize_target_grasp_pose=vis,
        print_env_info=False,
    )


def current_qpos(planner: BaseMotionPlanningSolver) -> np.ndarray:
    """The robot's current joint configuration (a copy)."""
    return planner.robot.get_qpos().cpu().numpy()[0].copy()


def end_qpos(qpos: np.ndarray, plan: Plan) -> np.ndarray:
    """A copy of ``qpos`` with its arm part set to where ``plan`` ends."""
    qpos = qpos.copy()
    qpos[: plan["position"].shape[1]] = plan["position"][-1]
    return qpos


def plan_screw(
    planner: BaseMotionPlanningSolver,
    pose: sapien.Pose,
    qpos: np.ndarray | None = None,
    *,
    qpos_steps: Sequence[float | None] = (None,),
    time_step: float | None = None,
) -> Plan | None:
    """Straight-line (screw) plan from ``qpos`` (default: the current qpos) to the TCP pose
    ``pose``; ``None`` on failure.

    Each joint-space step size of ``qpos_steps`` is tried in turn until one plans (``None``:
    mplib's default step). mplib's ``plan_screw`` fails spuriously when its last step happens
    to be shorter than 1e-4, so retrying with another step size can help. ``time_step`` is
    the plan's sampling time (default: the env's control time step).
    """
    if qpos is None:
        qpos = current_qpos(planner)
    if time_step is None:
        time_step = planner.base_env.control_timestep
    target = np.concatenate([pose.p, pose.q])
    for qpos_step in qpos_steps:
        step_kwargs = {} if qpos_step is None else {"qpos_step": qpos_step}
        result = planner.planner.plan_screw(target, qpos, time_step=time_step, **step_kwargs)
        if result["status"] == "Success":
            return result
    return None


def plan_screw_chain(
    planner: BaseMotionPlanningSolver,
    poses: Sequence[sapien.Pose],
    qpos: np.ndarray | None = None,
    *,
    qpos_steps: Sequence[float | None] = (None,),
    time_step: float | None = None,
) -> list[Plan] | None:
    """Straight-line plans through ``poses`` from ``qpos`` (default: the current qpos), each
    starting where the previous one ends; ``None`` if any fails.

    ``qpos_steps`` and ``time_step`` are passed to :func:`plan_screw` for every plan.
    """
    qpos = current_qpos(planner) if qpos is None else qpos.copy()
    plans = []
    for pose in poses:
        result = plan_screw(planner, pose, qpos, qpos_steps=qpos_steps, time_step=time_step)
        if result is None:
            return None
        plans.append(result)
        if len(result["position"]) > 0:
            qpos = end_qpos(qpos, result)
    return plans
