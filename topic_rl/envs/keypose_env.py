"""Key-pose actions: reach the next key end-effector pose through the env's own controller.

:class:`KeyPoseEnv` wraps a :class:`~topic_rl.envs.maniskill.ManiSkillEnv`. Its action is a
key pose ``[8]``: the tcp's target world pose (position, quaternion wxyz) and the gripper
command to hold from there. One step of this env is one key pose:

1. ``motion="straight"`` (the default; ManiSkill's ``pd_ee_delta_pose`` controller, the
   suites' own): the straight line from the current tcp pose to the target (linear
   position, slerp rotation) is cut into control steps of at most ``max_step_m`` /
   ``max_step_rad``, each commanded as the delta from the *current* tcp pose to the next
   waypoint (so the IK always solves a small step, and lag does not accumulate).
   ``motion="screw"`` (the ``pd_joint_pos`` controller): mplib plans the screw motion to the
   target in joint space, time-parameterised at ``joint_vel_limit`` of the arm's velocity
   and acceleration limits, as ManiSkill's motion-planning solutions (and so the demos) move,
   and the joint targets are followed step by step; the motion planner the RVT family leaves
   the motion to. A key pose it cannot plan to is held where the arm is;
2. the arm then holds the target until it is within ``pos_tolerance`` / ``rot_tolerance``
   or ``settle_steps`` have passed;
3. with ``refine_held`` > 0, while the fingers hold an object (the observation's full-pose
   object entry nearest the tcp, the key-pose head's rule), the key pose is read as the pose
   it puts that object at, with the object as it sits in the hand when the key pose is sent.
   After arrival the object's pose is read again and the tcp target corrected by the object's
   error, up to ``refine_held`` times, until the object is within ``refine_pos_tolerance`` /
   ``refine_rot_tolerance`` of where it should be (``refine_aim="target"``: each correction is
   added to the previous target, so the arm's shortfall under load is made up; ``"tcp"``: it
   is applied to the tcp where it is, as a re-plan from there; an error over 1 cm or 0.1 rad
   means the object is blocked, and corrections stop): a closed loop on the held object, what
   ManiSkill's own insertion solution does before it pushes the peg in (RVT-2's coarse-to-fine
   in time). An insertion's clearance (3 mm for PegInsertionSide) is below the tcp's
   tolerance and below how much a peg turns in the fingers on the way;
4. a changed gripper command is applied on arrival and held ``gripper_steps`` steps (with
   screw motions the arm stops where it is meanwhile, as ManiSkill's solvers close and open).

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
# each motion's controller (the env's control_mode)
MOTIONS = {"straight": "pd_ee_delta_pose", "screw": "pd_joint_pos"}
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
    # "straight" (pd_ee_delta_pose, the suites' controller) or "screw" (pd_joint_pos, mplib's
    # screw motions as ManiSkill's planners move; module docstring)
    motion: str = "straight"
    # what a correction moves by the held object's error: the previous target ("target", the
    # arm's shortfall under load kept: integral action) or the tcp where it is ("tcp": ManiSkill's
    # insertion solutions re-plan from where the arm is). PlugCharger replays its demos 4/20 -> 10/20
    # with screw motions and "tcp"; PegInsertionSide 9/20 -> 1/20 (BENCHMARKS.md, "The executor")
    refine_aim: str = "target"
    joint_vel_limit: float = 0.5  # screw: the fraction of the arm's joint velocity and acceleration limits

    def __post_init__(self):
        if self.motion not in MOTIONS:
            raise ValueError(f"executor.motion must be one of {sorted(MOTIONS)}, got {self.motion!r}")
        if self.refine_aim not in ("target", "tcp"):
            raise ValueError(f"executor.refine_aim must be 'target' or 'tcp', got {self.refine_aim!r}")
        if not 0 < self.joint_vel_limit <= 1:
            raise ValueError(f"executor.joint_vel_limit must be in (0, 1], got {self.joint_vel_limit}")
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
        env: an unbatched :class:`ManiSkillEnv` with the controller of ``cfg.motion``
            (``MOTIONS``: ``pd_ee_delta_pose`` for straight lines, ``pd_joint_pos`` for screw
            motions; :func:`~topic_rl.envs.factory.make_env` picks it).
        cfg: the executor's settings.
    """

    def __init__(self, env: ManiSkillEnv, cfg: ExecutorConfig | None = None):
        cfg = cfg or ExecutorConfig()
        if env.control_mode != MOTIONS[cfg.motion]:
            raise ValueError(f"{env.env_id}: key poses reached by {cfg.motion} motions are executed "
                             f"through the {MOTIONS[cfg.motion]} controller, this env uses "
                             f"{env.control_mode!r}; build it with make_env(..., executor=...), "
                             "which picks the controller")
        if env.batch_size != torch.Size([]):
            raise ValueError("KeyPoseEnv wraps one CPU env (batch_size []); run several in a "
                             "SerialEnv or ParallelEnv")
        super().__init__(device=env.device, batch_size=env.batch_size)
        self.env, self.cfg = env, cfg
        self.env_id, self.max_episode_steps = env.env_id, env.max_episode_steps
        controllers = env.base_env.agent.controller.controllers
        self._has_gripper = "gripper" in controllers
        if cfg.motion == "straight":
            arm = self._arm
            self._pos_scale = float(torch.as_tensor(arm.config.pos_upper).max())
            self._rot_scale = float(arm.config.rot_lower)  # ManiSkill scales rotations by rot_lower (signed)
        self._planner, self._planned_agent = None, None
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
        if self.cfg.motion == "screw":  # a joint controller has no end-effector pose of its own
            return self.env.base_env.agent.tcp.pose.raw_pose[0].float()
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

    def _screw_planner(self):
        """ManiSkill's motion-planning solver for this agent, for its mplib planner only (it
        plans dry; the steps are this env's, so each counts): built again when the task
        rebuilt its agent on reset."""
        agent = self.env.base_env.agent
        if self._planner is None or self._planned_agent is not agent:
            if self._has_gripper:
                from mani_skill.examples.motionplanning.panda.motionplanner import (
                    PandaArmMotionPlanningSolver as Solver,
                )
            else:
                from mani_skill.examples.motionplanning.panda.motionplanner_stick import (
                    PandaStickMotionPlanningSolver as Solver,
                )
            kwargs = {"visualize_target_grasp_pose": False} if self._has_gripper else {}
            self._planner = Solver(self.env.maniskill_env, debug=False, vis=False, base_pose=agent.robot.pose,
                                   print_env_info=False, joint_vel_limits=self.cfg.joint_vel_limit,
                                   joint_acc_limits=self.cfg.joint_vel_limit, **kwargs)
            self._planned_agent = agent
        return self._planner

    def _joint_action(self, arm_qpos, gripper: float) -> torch.Tensor:
        """The ``pd_joint_pos`` action: the arm's joint targets and the gripper command."""
        action = torch.zeros(self._width)
        arm = torch.as_tensor(arm_qpos, dtype=torch.float32).reshape(-1)
        action[: len(arm)] = arm
        if self._has_gripper:
            action[len(arm)] = gripper
        return action

    def _hold_action(self, target: torch.Tensor, gripper: float) -> torch.Tensor:
        """The action that keeps the arm on its way to ``target`` (world tcp pose)."""
        if self.cfg.motion == "screw":
            return self._joint_action(self._joint_target, gripper)
        return self._delta_action(target, gripper)

    # ------------------------------------------------------------------ EnvBase
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        out = self.env._reset(tensordict, **kwargs)
        self._gripper = 1.0  # ManiSkill resets the Panda's gripper open
        if self.cfg.motion == "screw":  # hold the arm where the reset put it
            self._joint_target = self._arm_qpos()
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
                target = pose_mul(pose_mul(goal, pose_inv(obj)), target if cfg.refine_aim == "target" else self.tcp_pose())
                if self._reach(target, cfg.refine_pos_tolerance, cfg.refine_rot_tolerance, inner):
                    stop = True
                    break
        if not stop and gripper != self._gripper:
            self._gripper = gripper
            if cfg.motion == "screw":
                # the arm stops where it is while the fingers move, as ManiSkill's solvers (and
                # so the demos) close and open: still settling onto the grasp, it would move
                # the object the fingers are closing on
                self._joint_target = self._arm_qpos()
            for _ in range(cfg.gripper_steps):
                if inner(self._hold_action(target, gripper)):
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
        if cfg.motion == "screw":
            # at least one control step: a key pose the arm is on (or cannot plan to) still
            # takes one, and leaves the observation it was reached with
            for qpos in self._screw_path(target) or [self._joint_target]:
                self._joint_target = qpos
                if inner(self._joint_action(qpos, self._gripper)):
                    return True
        else:
            dist, angle = pose_distance(start, target)
            n = max(1, math.ceil(max(float(dist) / cfg.max_step_m, float(angle) / cfg.max_step_rad)))
            for k in range(1, n + 1):
                if inner(self._delta_action(interpolate_pose(start, target, k / n), self._gripper)):
                    return True
        for _ in range(cfg.settle_steps):
            dist, angle = pose_distance(self.tcp_pose(), target)
            if dist <= pos_tolerance and angle <= rot_tolerance:
                break
            if inner(self._hold_action(target, self._gripper)):
                return True
        return False

    def _arm_qpos(self):
        """The arm's joint positions (the fingers' left out)."""
        qpos = self.env.base_env.agent.robot.get_qpos()[0]
        return qpos[: len(self.env.base_env.agent.controller.controllers["arm"].joints)].float()

    def _screw_path(self, target: torch.Tensor) -> list:
        """The arm's joint targets along mplib's screw motion to ``target`` (world tcp pose),
        one per control step; none where it finds no plan or cannot time the one it finds
        (mplib's ``RuntimeError``; the arm then holds: the settle
        steps count, so a policy that keeps asking for an unreachable pose runs out its
        episode instead of looping for free)."""
        solver = self._screw_planner()
        pose = target.double().cpu().numpy()
        qpos = solver.robot.get_qpos().cpu().numpy()[0]
        for _ in range(2):  # ManiSkill's solvers try twice: mplib's screw integrator gives up at times
            try:
                result = solver.planner.plan_screw(pose, qpos, time_step=self.env.base_env.control_timestep)
            except RuntimeError:  # mplib raises where it cannot time a path (TOPP): no plan either
                continue
            if result["status"] == "Success" and len(result["position"]):
                return list(result["position"])
        return []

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
