"""UnstackCube-v1: take the top cube off a two-cube stack and set it down on a goal disc.

A Franka Panda tabletop task for the FSAIL benchmark, built on ManiSkill3's ``BaseEnv`` the
way its StackCube/PickCube/PushCube tasks are, that needs an action none of those need: take
an object *off* another one and leave the one underneath undisturbed.

Scene and randomisation (all lengths in metres, the table top is ``z = 0``):

- cube B (green, half size 0.02) rests on the table with xy uniform in ``[-0.08, 0.08]^2``
  and a uniformly random yaw;
- cube A (red, same size) rests on top of B (``z = 0.06``), its xy offset from B's by at
  most ``STACK_XY_JITTER`` per axis, with its own random yaw;
- a visual-only goal disc of radius ``GOAL_RADIUS`` lies on the table at a distance drawn
  uniformly from ``[GOAL_MIN_DIST, GOAL_MAX_DIST]`` from the stack, in a random direction,
  rejection-sampled to stay inside the reachable patch ``GOAL_BOUNDS``.

Success (every condition at once, see :meth:`UnstackCubeEnv.evaluate`):

- A's xy is within ``GOAL_RADIUS`` of the goal centre and A rests on the table
  (``|z_A - 0.02| <= Z_TOL``);
- A is static (linear speed <= 0.01 m/s, angular speed <= 0.5 rad/s) and not grasped;
- B is still upright (its z axis within ``B_TILT_TOL`` rad of vertical), still on the table
  (``|z_B - 0.02| <= Z_TOL``) and within ``B_MOVE_TOL`` of its start xy;
- the arm is static-ish (every arm joint speed <= ``ROBOT_STATIC_QVEL`` rad/s).

Example:
    >>> import gymnasium as gym
    >>> import topic_rl.envs.tasks  # registers UnstackCube-v1
    >>> env = gym.make("UnstackCube-v1", obs_mode="state", control_mode="pd_joint_pos")
    >>> obs, info = env.reset(seed=0)  # doctest: +SKIP
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import sapien
import torch
from mani_skill.agents.robots import Panda
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.envs.utils import randomization
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils
from mani_skill.utils.building import actors
from mani_skill.utils.registration import register_env
from mani_skill.utils.scene_builder.table import TableSceneBuilder
from mani_skill.utils.structs.pose import Pose
from transforms3d.euler import euler2quat

#: Episode limit: planned demos take 119-171 steps (mean ~140 over 220 seeds, see
#: ``topic_rl.envs.solutions.unstack_cube``), so 200 leaves margin without allowing much dawdling.
MAX_EPISODE_STEPS = 200

CUBE_HALF_SIZE = 0.02
STACK_XY_RANGE = 0.08
STACK_XY_JITTER = 0.004
GOAL_RADIUS = 0.03
GOAL_MIN_DIST = 0.07
GOAL_MAX_DIST = 0.20
#: ``[[x_min, y_min], [x_max, y_max]]`` for the goal centre (robot base is at x = -0.615).
GOAL_BOUNDS = ((-0.22, -0.25), (0.15, 0.25))
_GOAL_CANDIDATES = 64

Z_TOL = 0.005
B_TILT_TOL = 0.15
B_MOVE_TOL = 0.02
ROBOT_STATIC_QVEL = 0.2
MAX_REWARD = 8.0


@register_env("UnstackCube-v1", max_episode_steps=MAX_EPISODE_STEPS)
class UnstackCubeEnv(BaseEnv):
    """Pick the red cube off the green one and put it down inside the goal disc."""

    SUPPORTED_ROBOTS = ["panda", "panda_wristcam"]
    agent: Panda

    cube_half_size = CUBE_HALF_SIZE
    goal_radius = GOAL_RADIUS

    def __init__(
        self,
        *args: Any,
        robot_uids: str = "panda",
        robot_init_qpos_noise: float = 0.02,
        **kwargs: Any,
    ) -> None:
        self.robot_init_qpos_noise = robot_init_qpos_noise
        super().__init__(*args, robot_uids=robot_uids, **kwargs)

    # ------------------------------------------------------------------ scene
    @property
    def _default_sensor_configs(self) -> list[CameraConfig]:
        pose = sapien_utils.look_at(eye=[0.3, 0, 0.6], target=[-0.1, 0, 0.1])
        return [CameraConfig("base_camera", pose, 128, 128, np.pi / 2, 0.01, 100)]

    @property
    def _default_human_render_camera_configs(self) -> CameraConfig:
        pose = sapien_utils.look_at([0.6, 0.7, 0.6], [0.0, 0.0, 0.35])
        return CameraConfig("render_camera", pose, 512, 512, 1, 0.01, 100)

    def _load_agent(self, options: dict) -> None:
        super()._load_agent(options, sapien.Pose(p=[-0.615, 0, 0]))

    def _load_scene(self, options: dict) -> None:
        self.table_scene = TableSceneBuilder(
            env=self, robot_init_qpos_noise=self.robot_init_qpos_noise
        )
        self.table_scene.build()
        h = self.cube_half_size
        self.cubeA = actors.build_cube(
            self.scene,
            half_size=h,
            color=[1, 0, 0, 1],
            name="cubeA",
            initial_pose=sapien.Pose(p=[0, 0, 3 * h]),
        )
        self.cubeB = actors.build_cube(
            self.scene,
            half_size=h,
            color=[0, 1, 0, 1],
            name="cubeB",
            initial_pose=sapien.Pose(p=[0, 0, h]),
        )
        self.goal_region = actors.build_red_white_target(
            self.scene,
            radius=self.goal_radius,
            thickness=1e-5,
            name="goal_region",
            add_collision=False,
            body_type="kinematic",
            initial_pose=sapien.Pose(p=[0.2, 0, 1e-3]),
        )
        self.cubeB_init_xy = torch.zeros((self.num_envs, 2), device=self.device)

    def _sample_goal_xy(self, stack_xy: torch.Tensor) -> torch.Tensor:
        """Goal centres ``GOAL_MIN_DIST..GOAL_MAX_DIST`` from ``stack_xy`` inside ``GOAL_BOUNDS``."""
        b = stack_xy.shape[0]
        dist = GOAL_MIN_DIST + torch.rand((b, _GOAL_CANDIDATES)) * (GOAL_MAX_DIST - GOAL_MIN_DIST)
        angle = torch.rand((b, _GOAL_CANDIDATES)) * (2 * math.pi)
        cand = stack_xy[:, None, :] + torch.stack(
            [dist * torch.cos(angle), dist * torch.sin(angle)], dim=-1
        )
        lo = torch.tensor(GOAL_BOUNDS[0])
        hi = torch.tensor(GOAL_BOUNDS[1])
        valid = ((cand >= lo) & (cand <= hi)).all(dim=-1)
        # first valid candidate; if none is valid (vanishingly rare) fall back to the clamped first
        first = torch.argmax(valid.int(), dim=1)
        goal = cand[torch.arange(b), first]
        return torch.where(valid.any(dim=1, keepdim=True), goal, goal.clamp(lo, hi))

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict) -> None:
        with torch.device(self.device):
            b = len(env_idx)
            h = self.cube_half_size
            self.table_scene.initialize(env_idx)

            xy_b = (torch.rand((b, 2)) * 2 - 1) * STACK_XY_RANGE
            xyz = torch.zeros((b, 3))
            xyz[:, :2] = xy_b
            xyz[:, 2] = h
            q = randomization.random_quaternions(b, lock_x=True, lock_y=True)
            self.cubeB.set_pose(Pose.create_from_pq(p=xyz.clone(), q=q))
            self.cubeB_init_xy[env_idx] = xy_b

            xyz[:, :2] = xy_b + (torch.rand((b, 2)) * 2 - 1) * STACK_XY_JITTER
            xyz[:, 2] = 3 * h
            q = randomization.random_quaternions(b, lock_x=True, lock_y=True)
            self.cubeA.set_pose(Pose.create_from_pq(p=xyz, q=q))

            goal = torch.zeros((b, 3))
            goal[:, :2] = self._sample_goal_xy(xy_b)
            goal[:, 2] = 1e-3
            self.goal_region.set_pose(Pose.create_from_pq(p=goal, q=euler2quat(0, np.pi / 2, 0)))

    # --------------------------------------------------------------- task logic
    @property
    def goal_pos(self) -> torch.Tensor:
        """Where cube A's centre should end up: the goal disc centre at cube height."""
        p = self.goal_region.pose.p.clone()
        p[:, 2] = self.cube_half_size
        return p

    def evaluate(self) -> dict[str, torch.Tensor]:
        h = self.cube_half_size
        pos_a = self.cubeA.pose.p
        pos_b = self.cubeB.pose.p
        a_in_goal = (
            torch.linalg.norm(pos_a[:, :2] - self.goal_pos[:, :2], dim=1) <= self.goal_radius
        )
        a_on_table = torch.abs(pos_a[:, 2] - h) <= Z_TOL
        is_cubeA_placed = a_in_goal & a_on_table
        is_cubeA_grasped = self.agent.is_grasping(self.cubeA)
        is_cubeA_static = self.cubeA.is_static(lin_thresh=1e-2, ang_thresh=0.5)

        qx, qy = self.cubeB.pose.q[:, 1], self.cubeB.pose.q[:, 2]
        b_up_cos = 1 - 2 * (qx**2 + qy**2)  # world-z component of B's z axis
        is_cubeB_undisturbed = (
            (b_up_cos >= math.cos(B_TILT_TOL))
            & (torch.abs(pos_b[:, 2] - h) <= Z_TOL)
            & (torch.linalg.norm(pos_b[:, :2] - self.cubeB_init_xy, dim=1) <= B_MOVE_TOL)
        )
        is_robot_static = self.agent.is_static(ROBOT_STATIC_QVEL)
        success = (
            is_cubeA_placed
            & is_cubeA_static
            & ~is_cubeA_grasped
            & is_cubeB_undisturbed
            & is_robot_static
        )
        return {
            "is_cubeA_grasped": is_cubeA_grasped,
            "is_cubeA_placed": is_cubeA_placed,
            "is_cubeA_static": is_cubeA_static,
            "is_cubeB_undisturbed": is_cubeB_undisturbed,
            "is_robot_static": is_robot_static,
            "success": success,
        }

    def _get_obs_extra(self, info: dict) -> dict[str, torch.Tensor]:
        tcp = self.agent.tcp.pose
        obs = {"tcp_pose": tcp.raw_pose, "goal_pos": self.goal_pos}
        if self.obs_mode_struct.use_state:
            obs.update(
                cubeA_pose=self.cubeA.pose.raw_pose,
                cubeB_pose=self.cubeB.pose.raw_pose,
                tcp_to_cubeA_pos=self.cubeA.pose.p - tcp.p,
                cubeA_to_goal_pos=self.goal_pos - self.cubeA.pose.p,
            )
        return obs

    def compute_dense_reward(self, obs: Any, action: torch.Tensor, info: dict) -> torch.Tensor:
        """Staged reward in ``[0, 8]``.

        reach A ``[0, 2]`` -> A grasped, carried to the goal ``[4, 5]`` -> A placed, released and
        still ``[6, 7]`` -> success ``8``. Every stage is scaled by ``0.5`` while cube B is
        knocked over or pushed away, so disturbing B never pays.
        """
        tcp_to_a = torch.linalg.norm(self.agent.tcp.pose.p - self.cubeA.pose.p, dim=1)
        reward = 2 * (1 - torch.tanh(5 * tcp_to_a))

        a_to_goal = torch.linalg.norm(self.goal_pos - self.cubeA.pose.p, dim=1)
        carry = 4 + (1 - torch.tanh(5 * a_to_goal))
        grasped = info["is_cubeA_grasped"]
        reward = torch.where(grasped, carry, reward)

        open_width = self.agent.robot.get_qlimits()[0, -1, 1] * 2
        openness = torch.sum(self.agent.robot.get_qpos()[:, -2:], dim=1) / open_width
        ungrasp = torch.where(grasped, openness, torch.ones_like(openness))
        speed = torch.linalg.norm(self.cubeA.linear_velocity, dim=1) * 10 + torch.linalg.norm(
            self.cubeA.angular_velocity, dim=1
        )
        still = 1 - torch.tanh(speed)
        placed = 6 + (ungrasp + still) / 2
        reward = torch.where(info["is_cubeA_placed"], placed, reward)

        reward = torch.where(info["is_cubeB_undisturbed"], reward, 0.5 * reward)
        reward = torch.where(info["success"], torch.full_like(reward, MAX_REWARD), reward)
        return reward

    def compute_normalized_dense_reward(
        self, obs: Any, action: torch.Tensor, info: dict
    ) -> torch.Tensor:
        return self.compute_dense_reward(obs=obs, action=action, info=info) / MAX_REWARD
