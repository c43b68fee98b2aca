"""PegInsertionSideGoal-v1: ManiSkill's PegInsertionSide with the peg centre's goal pose observed."""

from __future__ import annotations

import gymnasium as gym
import torch

import topic_rl.envs  # noqa: F401  (Vulkan set-up before sapien loads)
import topic_rl.envs.tasks  # noqa: F401  (registers PegInsertionSideGoal-v1)
from topic_rl.envs.tasks.peg_insertion_side import ENV_ID
from topic_rl.poses import pose_inv, pose_mul


def test_goal_pose_is_the_hole_moved_back_by_the_peg_half_length() -> None:
    env = gym.make(ENV_ID, obs_mode="state_dict", control_mode="pd_ee_delta_pose", sim_backend="cpu")
    try:
        for seed in (0, 1):
            obs, _ = env.reset(seed=seed)
            extra = obs["extra"]
            goal, hole, half = extra["goal_pose"][0], extra["box_hole_pose"][0], extra["peg_half_size"][0, 0]
            # the goal in the hole's frame: the peg's half length back along the hole's axis (x)
            rel = pose_mul(pose_inv(hole), goal)
            assert torch.allclose(rel[:3], torch.stack([-half, torch.tensor(0.0), torch.tensor(0.0)]), atol=1e-5)
            assert torch.allclose(rel[3:].abs(), torch.tensor([1.0, 0, 0, 0]), atol=1e-5)
            # every entry of ManiSkill's own task is there too, unchanged
            assert {"tcp_pose", "peg_pose", "peg_half_size", "box_hole_pose", "box_hole_radius"} <= set(extra)
            step = env.step(env.action_space.sample() * 0)[0]["extra"]["goal_pose"]
            assert torch.allclose(step, extra["goal_pose"], atol=1e-6)  # fixed within an episode
    finally:
        env.close()

