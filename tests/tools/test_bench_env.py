import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tools"))

from bench_env import ReplayPolicy, action_table, make_envs, overhead_us_per_step  # noqa: E402


def test_both_loops_replay_the_same_episodes():
    """The bench's premise: raw ManiSkill and the wrapper, given the same seeds in the same
    order and the same action table, simulate the same states, across an episode reset."""
    raw, wrapped = make_envs("PushCube-v1", "state", "pd_ee_delta_pose", max_episode_steps=10)
    try:
        actions = action_table(raw, 25)
        seeds = iter(range(100))
        obs, _ = raw.reset(seed=next(seeds))
        raw_obs = []
        for action in actions:
            obs, _, terminated, truncated, _ = raw.step(action[None])
            raw_obs.append(obs[0])
            if bool(terminated | truncated):
                obs, _ = raw.reset(seed=next(seeds))
        rollout = wrapped.rollout(len(actions), ReplayPolicy(actions), break_when_any_done=False)
        assert rollout["next", "done"].sum() == 2  # two episodes ended: the reset is covered
        torch.testing.assert_close(rollout["next", "observation"], torch.stack(raw_obs))
    finally:
        raw.close()
        wrapped.close()


def test_overhead_is_measured_without_the_simulator_and_restores_it():
    raw, wrapped = make_envs("PushCube-v1", "state", "pd_ee_delta_pose", max_episode_steps=10)
    try:
        actions = action_table(raw, 30)
        before = wrapped.rollout(3, ReplayPolicy(actions), break_when_any_done=False)
        overhead = overhead_us_per_step(wrapped, actions, rounds=2)
        assert 0 < overhead < 5000  # microseconds per step: far below a simulator step
        after = wrapped.rollout(12, ReplayPolicy(actions), break_when_any_done=False)
        assert after["next", "done"].sum() == 1  # the real step again: the time limit ends the episode
        assert not torch.equal(after["next", "observation"][1], after["next", "observation"][2])
        assert before["next", "observation"].shape[-1] == after["next", "observation"].shape[-1]
    finally:
        raw.close()
        wrapped.close()
