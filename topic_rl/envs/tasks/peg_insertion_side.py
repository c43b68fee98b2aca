"""PegInsertionSideGoal-v1: ManiSkill3's PegInsertionSide-v1 whose state observation also
reports ``goal_pose``, where the peg's centre lies once its head is in the hole.

``goal_pose`` is ManiSkill's own quantity (``PegInsertionSideEnv.goal_pose``: the hole's pose
moved back along its axis by the peg's half length, the pose ManiSkill's motion planner aims
the peg by); its ``PegInsertionSide-v1`` does not put it in the observation. It is a function
of entries the observation has (``box_hole_pose`` and ``peg_half_size``), so it adds no
information a policy could not compute; it adds a *frame*. The key-pose head sends a key pose
as an offset in an observed frame, for the tcp or for the object in the hand
(:class:`~topic_rl.modules.keypose_head.KeyPoseHead`): in ``box_hole_pose`` the peg's centre
at insertion lies at minus its
half length, which is drawn per episode (8.5 to 12.5 cm), so one offset cannot fit every
peg; in ``goal_pose`` it lies at the origin for every peg (measured over the 100 demos:
std 2 mm across the hole's axis, docs/tasks.md). A point cloud shows a policy the peg's
head; a state observation has to name it.

Everything else (scene, randomisation, success, reward, episode limit) is ManiSkill's, and
its planner solution solves it (:mod:`topic_rl.envs.solutions`).

Example:
    >>> import gymnasium as gym
    >>> import topic_rl.envs.tasks  # registers PegInsertionSideGoal-v1
    >>> env = gym.make("PegInsertionSideGoal-v1", obs_mode="state_dict")  # doctest: +SKIP
    >>> obs, _ = env.reset(seed=0)  # doctest: +SKIP
    >>> obs["extra"]["goal_pose"].shape  # doctest: +SKIP
    torch.Size([1, 7])
"""

from __future__ import annotations

from mani_skill.envs.tasks.tabletop.peg_insertion_side import PegInsertionSideEnv
from mani_skill.utils.registration import register_env

ENV_ID = "PegInsertionSideGoal-v1"


@register_env(ENV_ID, max_episode_steps=100)
class PegInsertionSideGoalEnv(PegInsertionSideEnv):
    """PegInsertionSide-v1 with ``extra/goal_pose`` (the peg centre's pose at insertion) in
    state observations."""

    def _get_obs_extra(self, info: dict):
        obs = super()._get_obs_extra(info)
        if self.obs_mode_struct.use_state:
            obs["goal_pose"] = self.goal_pose.raw_pose
        return obs


__all__ = ["ENV_ID", "PegInsertionSideGoalEnv"]
