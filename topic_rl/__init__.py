"""topic-rl: few-shot continual imitation learning (FSAIL) on ManiSkill3 with TorchRL."""

from topic_rl.envs.vulkan import configure_vulkan

# SAPIEN reads its Vulkan set-up when first imported: configure it before anything else can.
configure_vulkan()

__version__ = "0.1.0"
