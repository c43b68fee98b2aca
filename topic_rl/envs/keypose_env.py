"""Key-pose actions: reach the next key end-effector pose through the env's own controller.

:class:`KeyPoseEnv` wraps a :class:`~topic_rl.envs.maniskill.ManiSkillEnv` whose controller
is ManiSkill's ``pd_ee_delta_pose`` (the suites' controller). Its action is a key pose
``[8]``: the tcp's target world pose (position, quaternion wxyz) and the gripper command to
hold from there. One step of this env is one key pose:

1. the straight line from the current tcp pose to the target (linear position, slerp
   rotation) is cut into control steps of at most ``max_step_m`` / ``max_step_rad``, each
   commanded as the delta from the *current* tcp pose to the next waypoint (so the IK
   always solves a small step, and lag does not accumulate);
2. the arm then holds the target until it is within ``pos_tolerance`` / ``rot_tolerance``
   or ``settle_steps`` have passed;
3. with ``refine_held`` > 0, while the fingers hold an object (the observation's full-pose
   object entry nearest the tcp, the key-pose head's rule), the key pose is read as the pose
   it puts that object at, with the object as it sits in the hand when the key pose is sent.
   After arrival the object's pose is read again and the tcp target corrected by the object's
   error, up to ``refine_held`` times, until the object is within ``refine_pos_tolerance`` /
   ``refine_rot_tolerance`` of where it should be (each correction is added to the previous
   target, so the arm's shortfall under load is made up; an error over 1 cm or 0.1 rad means
   the object is blocked, and corrections stop): a closed loop on the held object, what
   ManiSkill's own insertion solution does before it pushes the peg in (RVT-2's coarse-to-fine
   in time). An insertion's clearance (3 mm for PegInsertionSide) is below the tcp's
   tolerance and below how much a peg turns in the fingers on the way;
4. a changed gripper command is applied on arrival and held ``gripper_steps`` steps.

Every inner control step counts toward the inner env's episode limit; the step ends at once
when the inner episode ends. ``success`` is the task's success at *any* inner step (so
``success_once`` over key-pose steps is ``success_once`` over control steps), ``reward`` the
sum, and ``inner_steps`` how many control steps the key pose took: dense and key-pose
policies are compared on the same episodes and budget.

Example:
    >>> from topic_rl.envs import ManiSkillEnv
    >>> from topic_rl.envs.keypose_env import KeyPoseEnv
    >>> env = KeyPoseEnv(ManiSkillEnv("PickCube-v1", obs_mode="state_dict",
    ...                               control_mode="pd_ee_delta_pose"))  # doctest: +SKIP
    >>> td = env.reset()  # doctest: +SKIP
    >>> td["action"] = env.current_keypose()  # doctest: +SKIP
    >>> env.step(td)["next", "inner_steps"]  # doctest: +SKIP
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torchrl.data import Unbounded
from torchrl.envs import EnvBase

from topic_rl.envs.maniskill import ManiSkillEnv
from topic_rl.poses import (
    holdable,
    interpolate_pose,
    matrix_to_euler_xyz,
    nearest_held,
    pose_distance,
    pose_inv,
    pose_mul,
    quat_to_matrix,
    standardize,
)

KEYPOSE_DIM = 8
REFINE_RADIUS_M, REFINE_RADIUS_RAD = 0.01, 0.1  # a held object's error past which corrections stop


@dataclass(frozen=True)
class ExecutorConfig:
    """How a key pose is reached (see module docstring)."""

    max_step_m: float = 0.01
    max_step_rad: float = 0.05
    pos_tolerance: float = 0.004
    rot_tolerance: float = 0.05
    settle_steps: int = 8
    gripper_steps: int = 6
    max_inner_steps: int = 100  # per key pose, motion and holds together
    # corrections of a held object's pose per key pose (0: the tcp's pose only). 3, as ManiSkill's
    # insertion planner re-reads the peg 3 times: fsail15's base session 0.08 -> 0.64 on
    # PegInsertionSide, the other tasks unchanged (docs/experiments/2026-12-24-peg-goal.md)
    refine_held: int = 3
    refine_pos_tolerance: float = 0.001
    refine_rot_tolerance: float = 0.01

    def __post_init__(self):
        if self.refine_held < 0:
            raise ValueError(f"executor.refine_held must be 0 or more, got {self.refine_held}")
        for name in ("max_step_m", "max_step_rad", "pos_tolerance", "rot_tolerance",
                     "refine_pos_tolerance", "refine_rot_tolerance"):
            if not getattr(self, name) > 0:
                raise ValueError(f"executor.{name} must be positive, got {getattr(self, name)}")
        if self.max_inner_steps < 1:
            raise ValueError(f"executor.max_inner_steps must be at least 1, got {self.max_inner_steps}")


class KeyPoseEnv(EnvBase):
    """A ManiSkill env whose actions are key poses (see module docstring).

    Args:
        env: an unbatched :class:`ManiSkillEnv` with the ``pd_ee_delta_pose`` controller.
        cfg: the executor's settings.
    """

    def __init__(self, env: ManiSkillEnv, cfg: ExecutorConfig | None = None):
        if env.control_mode != "pd_ee_delta_pose":
            raise ValueError(f"{env.env_id}: key-pose actions are executed through the "
                             f"pd_ee_delta_pose controller, this env uses {env.control_mode!r}; "
                             "set the task's control_mode to pd_ee_delta_pose")
        if env.batch_size != torch.Size([]):
            raise ValueError("KeyPoseEnv wraps one CPU env (batch_size []); run several in a "
                             "SerialEnv or ParallelEnv")
        super().__init__(device=env.device, batch_size=env.batch_size)
        self.env, self.cfg = env, cfg or ExecutorConfig()
        self.env_id, self.max_episode_steps = env.env_id, env.max_episode_steps
        arm = self._arm
        self._pos_scale = float(torch.as_tensor(arm.config.pos_upper).max())
        self._rot_scale = float(arm.config.rot_lower)  # ManiSkill scales rotations by rot_lower (signed)
        self._has_gripper = env.native_action_dim >= 7
        self._width = int(env.action_spec.shape[-1])
        self._gripper = 1.0
        self.action_spec = Unbounded(shape=(KEYPOSE_DIM,), dtype=torch.float32, device=self.device)
        obs = env.observation_spec.clone()
        obs["inner_steps"] = Unbounded(shape=(1,), dtype=torch.int64, device=self.device)
        self.observation_spec = obs
        self.reward_spec = env.reward_spec.clone()
        self.done_spec = env.done_spec.clone()

    # ------------------------------------------------------------------ poses
    @property
    def _arm(self):
        # looked up every time: tasks that rebuild their scene on reset (PegInsertionSide's
        # random peg sizes) build a new agent and controllers with it
        return self.env.base_env.agent.controller.controllers["arm"]

    def tcp_pose(self) -> torch.Tensor:
        """The controlled link's world pose ``[7]``."""
        return self._arm.ee_pose.raw_pose[0].float()

    def current_keypose(self) -> torch.Tensor:
        """Stay where you are: the current tcp pose with the current gripper command."""
        return torch.cat([self.tcp_pose(), torch.tensor([self._gripper])])

    def _delta_action(self, waypoint: torch.Tensor, gripper: float) -> torch.Tensor:
        """The normalised ``pd_ee_delta_pose`` action from the current tcp pose to ``waypoint``
        (world), both taken in the controller's root frame."""
        to_base = pose_inv(self._arm.root_link.pose.raw_pose[0].float())
        cur = pose_mul(to_base, self.tcp_pose())
        goal = pose_mul(to_base, waypoint)
        dpos = (goal[:3] - cur[:3]) / self._pos_scale
        # the controller composes rotations in the root frame: q_new = delta * q_now
        delta = quat_to_matrix(goal[3:]) @ quat_to_matrix(cur[3:]).T
        drot = matrix_to_euler_xyz(delta) / self._rot_scale
        action = torch.zeros(self._width)
        action[:3] = dpos.clamp(-1, 1)
        norm = drot.norm()
        action[3:6] = drot / norm if norm > 1 else drot
        if self._has_gripper:
            action[6] = gripper
        return action

    # ------------------------------------------------------------------ EnvBase
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        out = self.env._reset(tensordict, **kwargs)
        self._gripper = 1.0  # ManiSkill resets the Panda's gripper open
        out.set("inner_steps", torch.zeros(1, dtype=torch.int64, device=self.device))
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        key = tensordict.get("action").float().reshape(-1)[:KEYPOSE_DIM]
        target = torch.cat([key[:3], standardize(key[3:7])])
        gripper = float(key[7].clamp(-1, 1)) if self._has_gripper else self._gripper
        cfg, raw = self.cfg, self.env.maniskill_env
        state = {"steps": 0, "reward": 0.0, "success": False, "obs": None, "flags": None}

        def inner(action: torch.Tensor) -> bool:
            """One control step; True when the key pose must stop (episode over or cap)."""
            obs, reward, terminated, truncated, info = raw.step(action[: self.env.native_action_dim].unsqueeze(0))
            state["steps"] += 1
            state["reward"] += float(reward.reshape(-1)[0])
            state["success"] |= bool(torch.as_tensor(info["success"]).reshape(-1)[0])
            state["obs"], state["flags"] = obs, (terminated, truncated, info["success"])
            return bool((terminated | truncated).reshape(-1)[0]) or state["steps"] >= cfg.max_inner_steps

        held = self._held_object(tensordict.get("observation", None)) if cfg.refine_held else None
        stop = self._reach(target, cfg.pos_tolerance, cfg.rot_tolerance, inner)
        if held is not None and not stop:
            key, in_hand = held
            goal = pose_mul(target, in_hand)  # where this key pose puts the held object
            for _ in range(cfg.refine_held):
                obj = self._entry_pose(state["obs"], key)
                dist, angle = pose_distance(obj, goal)
                if dist <= cfg.refine_pos_tolerance and angle <= cfg.refine_rot_tolerance:
                    break
                if dist > REFINE_RADIUS_M or angle > REFINE_RADIUS_RAD:
                    break  # blocked (a jammed insertion): more corrections would only push harder
                # the target moves by the object's error, target' = goal * obj^-1 * target: what
                # the arm falls short of its target by under load is kept (integral action; a
                # target re-based on the tcp's pose would repeat the same shortfall)
                target = pose_mul(pose_mul(goal, pose_inv(obj)), target)
                if self._reach(target, cfg.refine_pos_tolerance, cfg.refine_rot_tolerance, inner):
                    stop = True
                    break
        if not stop and gripper != self._gripper:
            self._gripper = gripper
            for _ in range(cfg.gripper_steps):
                if inner(self._delta_action(target, gripper)):
                    break
        self._gripper = gripper
        terminated, truncated, success = state["flags"]
        out = self.env._flags(torch.as_tensor(terminated), torch.as_tensor(truncated),
                              torch.as_tensor(state["success"]))
        out["reward"] = torch.tensor([state["reward"]], dtype=torch.float32, device=self.device)
        out["inner_steps"] = torch.tensor([state["steps"]], dtype=torch.int64, device=self.device)
        return self.env._pack(state["obs"], out)

    def _reach(self, target: torch.Tensor, pos_tolerance: float, rot_tolerance: float, inner) -> bool:
        """The straight line to ``target``, then settling until within the tolerances; True
        when ``inner`` says the key pose must stop."""
        cfg, start = self.cfg, self.tcp_pose()
        dist, angle = pose_distance(start, target)
        n = max(1, math.ceil(max(float(dist) / cfg.max_step_m, float(angle) / cfg.max_step_rad)))
        for k in range(1, n + 1):
            if inner(self._delta_action(interpolate_pose(start, target, k / n), self._gripper)):
                return True
        for _ in range(cfg.settle_steps):
            dist, angle = pose_distance(self.tcp_pose(), target)
            if dist <= pos_tolerance and angle <= rot_tolerance:
                break
            if inner(self._delta_action(target, self._gripper)):
                return True
        return False

    @staticmethod
    def _entry_pose(obs, key: str) -> torch.Tensor:
        """The world pose ``[7]`` of ``extra/<key>`` in an observation (a TensorDict or
        ManiSkill's nested dict with its batch of one)."""
        return torch.as_tensor(obs["extra"][key]).reshape(-1)[:7].float()

    def _held_object(self, obs) -> tuple[str, torch.Tensor] | None:
        """``(entry, tcp^-1 * object)`` for the object the fingers hold, or ``None``."""
        if obs is None or "extra" not in obs.keys() or "agent" not in obs.keys():
            return None
        extra = obs["extra"]
        names = [k for k in extra.keys() if k.endswith("_pose") and k != "tcp_pose" and holdable(k)
                 and torch.as_tensor(extra[k]).numel() == 7]
        if not names:
            return None
        tcp = self.tcp_pose()
        poses = torch.stack([self._entry_pose(obs, k) for k in names])
        qpos = torch.as_tensor(obs["agent"]["qpos"]).reshape(-1).float()
        held, i = nearest_held(poses[:, :3], tcp[:3], qpos)
        if not bool(held):
            return None
        return names[int(i)], pose_mul(pose_inv(tcp), poses[int(i)])

    def _set_seed(self, seed: int | None) -> None:
        self.env._set_seed(seed)

    @property
    def base_env(self):
        return self.env.base_env

    def render(self) -> torch.Tensor:
        return self.env.render()

    def close(self, *, raise_if_closed: bool = True) -> None:
        env = getattr(self, "env", None)
        if env is not None:
            env.close(raise_if_closed=False)
        super().close(raise_if_closed=raise_if_closed)
