"""Env throughput: TorchRL wrapper (ManiSkillEnv.rollout) against raw ManiSkill, same run.

Both loops step the same task, controller and obs mode with uniform random actions and reset
at episode end; rounds alternate between the two so machine noise hits both alike. The last
line printed is a JSON object of the figures.

    python tools/bench_env.py [--env-id PickCube-v1] [--obs-mode state] [--steps 2000]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

import topic_rl  # noqa: F401  (Vulkan before sapien)


def raw_steps_per_s(env, steps: int) -> float:
    space = env.unwrapped.single_action_space
    low, high = torch.as_tensor(space.low), torch.as_tensor(space.high)
    env.reset(seed=0)
    t0 = time.perf_counter()
    for _ in range(steps):
        action = low + (high - low) * torch.rand(1, low.numel())
        _, _, terminated, truncated, _ = env.step(action)
        if bool(terminated | truncated):
            env.reset()
    return steps / (time.perf_counter() - t0)


def torchrl_steps_per_s(env, steps: int) -> float:
    env.set_seed(0)
    t0 = time.perf_counter()
    env.rollout(steps, break_when_any_done=False)
    return steps / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--env-id", default="PickCube-v1")
    parser.add_argument("--obs-mode", default="state")
    parser.add_argument("--control-mode", default="pd_ee_delta_pose")
    parser.add_argument("--max-episode-steps", type=int, default=150)
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(1)

    import gymnasium as gym
    import mani_skill.envs  # noqa: F401

    from topic_rl.envs import ManiSkillEnv

    kwargs = dict(obs_mode=args.obs_mode, control_mode=args.control_mode,
                  max_episode_steps=args.max_episode_steps)
    raw = gym.make(args.env_id, num_envs=1, sim_backend="cpu", **kwargs)
    wrapped = ManiSkillEnv(args.env_id, **kwargs)
    raw_steps_per_s(raw, 100)  # warm-up
    torchrl_steps_per_s(wrapped, 100)
    raw_rates, rl_rates = [], []
    for _ in range(args.rounds):
        raw_rates.append(raw_steps_per_s(raw, args.steps))
        rl_rates.append(torchrl_steps_per_s(wrapped, args.steps))
        print(f"raw {raw_rates[-1]:.0f} steps/s   torchrl {rl_rates[-1]:.0f} steps/s")
    raw_med, rl_med = statistics.median(raw_rates), statistics.median(rl_rates)
    print(json.dumps({
        "env_id": args.env_id, "obs_mode": args.obs_mode, "control_mode": args.control_mode,
        "steps_per_round": args.steps, "rounds": args.rounds,
        "raw_steps_per_s": round(raw_med, 1), "torchrl_steps_per_s": round(rl_med, 1),
        "ratio": round(rl_med / raw_med, 3),
    }))


if __name__ == "__main__":
    main()
