"""ManiSkill3 tasks as TorchRL environments, FSAIL suites, and the Vulkan set-up.

Importing this package configures Vulkan for SAPIEN (see :mod:`topic_rl.envs.vulkan`), so
import it before ``sapien`` or ``mani_skill``.
"""

from topic_rl.envs.vulkan import configure_vulkan

configure_vulkan()

from topic_rl.envs.factory import make_env, make_parallel_env  # noqa: E402
from topic_rl.envs.maniskill import ManiSkillEnv  # noqa: E402
from topic_rl.envs.suite import Suite, SuiteError, TaskSpec, load_suite  # noqa: E402

__all__ = [
    "ManiSkillEnv",
    "Suite",
    "SuiteError",
    "TaskSpec",
    "configure_vulkan",
    "load_suite",
    "make_env",
    "make_parallel_env",
]
