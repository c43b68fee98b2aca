"""Custom ManiSkill3 tasks of the project; importing this package registers them.

The parent package :mod:`topic_rl.envs` configures Vulkan on import, before sapien loads.

- ``UnstackCube-v1`` (:mod:`topic_rl.envs.tasks.unstack_cube`): take the red cube off the
  green one and set it down on a goal disc; planner demos in
  :mod:`topic_rl.envs.solutions.unstack_cube`.
- ``PegInsertionSideGoal-v1`` (:mod:`topic_rl.envs.tasks.peg_insertion_side`): ManiSkill's
  PegInsertionSide-v1 with the peg centre's goal pose in the observation; ManiSkill's planner.
"""

from topic_rl.envs.tasks.peg_insertion_side import PegInsertionSideGoalEnv
from topic_rl.envs.tasks.unstack_cube import UnstackCubeEnv

__all__ = ["PegInsertionSideGoalEnv", "UnstackCubeEnv"]
