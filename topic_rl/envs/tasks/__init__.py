"""Custom ManiSkill3 tasks of the project; importing this package registers them.

The parent package :mod:`topic_rl.envs` configures Vulkan on import, before sapien loads.

- ``UnstackCube-v1`` (:mod:`topic_rl.envs.tasks.unstack_cube`): take the red cube off the
  green one and set it down on a goal disc; planner demos in
  :mod:`topic_rl.envs.solutions.unstack_cube`.
"""

from topic_rl.envs.tasks.unstack_cube import UnstackCubeEnv

__all__ = ["UnstackCubeEnv"]
