"""UnstackCube-v1 in real (CPU) simulation: building, stepping, reset state and the planner demo."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

import topic_rl.envs  # noqa: F401  (Vulkan set-up before sapien loads)
import topic_rl.envs.tasks  # noqa: F401  (registers UnstackCube-v1)
from topic_rl.envs.solutions.unstack_cube import solve

ENV_ID = "UnstackCube-v1"


@pytest.mark.parametrize("obs_mode", ["state", "state_dict"])
@pytest.mark.parametrize("control_mode", ["pd_joint_pos", "pd_ee_delta_pose"])
def test_builds_and_steps(obs_mode: str, control_mode: str) -> None:
    env = gym.make(
        ENV_ID,
        obs_mode=obs_mode,
        control_mode=control_mode,
        reward_mode="normalized_dense",
        sim_backend="cpu",
        num_envs=1,
    )
    try:
        obs, info = env.reset(seed=0)
        assert not bool(info["success"].item())
        base = env.unwrapped
        # at reset cube A sits on cube B and the goal lies off the stack
        assert torch.allclose(base.cubeA.pose.p[:, :2], base.cubeB.pose.p[:, :2], atol=0.01)
        assert float(base.cubeA.pose.p[0, 2]) > 0.05
        gap = torch.linalg.norm(base.goal_pos[:, :2] - base.cubeB.pose.p[:, :2], dim=1)
        assert 0.06 <= float(gap.item()) <= 0.21
        # random absolute joint targets can swing the arm into the stack: seed them
        env.action_space.seed(0)
        if obs_mode == "state":
            assert obs.ndim == 2 and obs.shape[0] == 1 and torch.isfinite(obs).all()
        else:
            for key in ("tcp_pose", "goal_pos", "cubeA_pose", "cubeB_pose"):
                assert key in obs["extra"]
        for _ in range(3):
            obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
            assert torch.isfinite(reward).all()
            assert 0.0 <= float(reward.item()) <= 1.0
    finally:
        env.close()


def test_solution_succeeds_and_replays() -> None:
    kwargs = dict(
        obs_mode="none", control_mode="pd_joint_pos", render_mode="rgb_array", sim_backend="cpu"
    )
    env = gym.make(ENV_ID, **kwargs)
    actions: list[np.ndarray] = []
    step = env.step

    def recording_step(action: np.ndarray) -> tuple[Any, ...]:
        actions.append(np.asarray(action).copy())
        return step(action)

    env.step = recording_step  # type: ignore[method-assign]
    try:
        successes = []
        for seed in (0, 1):
            actions.clear()
            res = solve(env, seed=seed)
            ok = res != -1 and bool(res[-1]["success"].item())
            successes.append(ok)
            if ok:
                replay = gym.make(ENV_ID, **kwargs)
                try:
                    replay.reset(seed=seed)
                    for action in actions:
                        *_, info = replay.step(action)
                    assert bool(info["success"].item()), "replaying the demo did not succeed"
                finally:
                    replay.close()
                break
        assert any(successes), "the planner solved neither seed"
    finally:
        env.close()
