"""ManiSkill3 tasks as TorchRL environments, FSAIL suites, and the Vulkan set-up."""

from topic_rl.envs.vulkan import configure_vulkan

configure_vulkan()
