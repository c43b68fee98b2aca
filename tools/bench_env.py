"""Env throughput: TorchRL wrapper (ManiSkillEnv.rollout) against raw ManiSkill, same run.

Both loops replay the same episodes: the same reset seeds, in the same order, and one fixed
table of uniform random actions (drawn once), so the simulator does the same work in both
and the difference is the wrapper's (random actions drawn in each loop make each loop's own
contacts, whose cost varies more between rounds than the wrapper costs). Episodes reset at
their end. Rounds alternate between the two loops so machine noise hits both alike; each is
timed by the wall clock and by the process's CPU time (``time.process_time``). ``ratio``
(``cpu_ratio``) is the median over rounds of each round's wrapper / raw steps per second by
the wall clock (by CPU time). The last line printed is a JSON object of the figures.

    python tools/bench_env.py [--env-id PickCube-v1] [--obs-mode state] [--steps 2000]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

import topic_rl  # noqa: F401  (Vulkan before sapien)

SEEDS = 100_000  # reset seeds 0, 1, ... in order: more than any run resets


class ReplayPolicy:
    """The action table's rows in order, one per call (a TorchRL rollout policy)."""

    def __init__(self, actions: torch.Tensor):
        self.actions, self.i = actions, 0

    def __call__(self, td):
        self.i += 1
        return td.set("action", self.actions[self.i - 1])


def raw_steps_per_s(env, actions: torch.Tensor, seeds) -> tuple[float, float]:
    """Steps per second of raw ManiSkill over ``actions``: (wall clock, CPU time)."""
    t0, c0 = time.perf_counter(), time.process_time()
    env.reset(seed=next(seeds))
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action[None])
        if bool(terminated | truncated):
            env.reset(seed=next(seeds))
    return len(actions) / (time.perf_counter() - t0), len(actions) / (time.process_time() - c0)


def torchrl_steps_per_s(env, actions: torch.Tensor) -> tuple[float, float]:
    """Steps per second of ``ManiSkillEnv.rollout`` over ``actions``: (wall clock, CPU time)."""
    t0, c0 = time.perf_counter(), time.process_time()
    env.rollout(len(actions), ReplayPolicy(actions), break_when_any_done=False)
    return len(actions) / (time.perf_counter() - t0), len(actions) / (time.process_time() - c0)


def overhead_us_per_step(env, actions: torch.Tensor, rounds: int = 5) -> float:
    """The wrapper's rollout cost per step, microseconds, with ManiSkill's step stubbed out
    (a recorded, non-terminal step returned at once): what TorchRL and the wrapper add to each
    simulator step. Median over ``rounds``; the env's own ``step`` is restored after."""
    inner = env.maniskill_env
    obs, reward, terminated, truncated, info = inner.step(actions[0][None])
    recorded = (obs, reward, torch.zeros_like(terminated), torch.zeros_like(truncated), info)
    inner.step = lambda action: recorded  # an instance attribute shadows the wrapper's method
    try:
        times = []
        for _ in range(rounds):
            t0 = time.perf_counter()
            env.rollout(len(actions), ReplayPolicy(actions), break_when_any_done=False)
            times.append((time.perf_counter() - t0) / len(actions) * 1e6)
    finally:
        del inner.step
    return statistics.median(times)


def make_envs(env_id: str, obs_mode: str, control_mode: str, max_episode_steps: int):
    """Raw ManiSkill and the wrapper on the same task; the wrapper resets with seeds 0, 1, ..."""
    import gymnasium as gym
    import mani_skill.envs  # noqa: F401

    from topic_rl.envs import ManiSkillEnv

    kwargs = dict(obs_mode=obs_mode, control_mode=control_mode, max_episode_steps=max_episode_steps)
    raw = gym.make(env_id, num_envs=1, sim_backend="cpu",
                   render_backend="gpu" if torch.cuda.is_available() else "cpu", **kwargs)
    return raw, ManiSkillEnv(env_id, reset_seeds=range(SEEDS), **kwargs)


def action_table(raw, steps: int, seed: int = 0) -> torch.Tensor:
    """``[steps, A]`` uniform random actions within the controller's bounds."""
    space = raw.unwrapped.single_action_space
    low, high = torch.as_tensor(space.low), torch.as_tensor(space.high)
    return low + (high - low) * torch.rand(steps, low.numel(), generator=torch.Generator().manual_seed(seed))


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

    raw, wrapped = make_envs(args.env_id, args.obs_mode, args.control_mode, args.max_episode_steps)
    actions = action_table(raw, args.steps)
    raw_seeds = iter(range(SEEDS))  # the wrapper takes the same seeds in the same order
    raw_steps_per_s(raw, actions[:100], raw_seeds)  # warm-up: one episode each
    torchrl_steps_per_s(wrapped, actions[:100])
    raw_rates, rl_rates = [], []  # per round: (wall, cpu)
    for _ in range(args.rounds):
        raw_rates.append(raw_steps_per_s(raw, actions, raw_seeds))
        rl_rates.append(torchrl_steps_per_s(wrapped, actions))
        (rw, rc), (tw, tc) = raw_rates[-1], rl_rates[-1]
        print(f"raw {rw:.0f} steps/s ({rc:.0f} per CPU second)   torchrl {tw:.0f} steps/s ({tc:.0f})   "
              f"ratio {tw / rw:.3f} ({tc / rc:.3f})")

    overhead = overhead_us_per_step(wrapped, actions[:1000])
    print(f"wrapper overhead with the simulator stubbed out: {overhead:.1f} us per step")

    def median(values) -> float:
        return round(statistics.median(values), 3)

    print(json.dumps({
        "env_id": args.env_id, "obs_mode": args.obs_mode, "control_mode": args.control_mode,
        "steps_per_round": args.steps, "rounds": args.rounds,
        "raw_steps_per_s": median(r[0] for r in raw_rates), "torchrl_steps_per_s": median(r[0] for r in rl_rates),
        "raw_steps_per_cpu_s": median(r[1] for r in raw_rates),
        "torchrl_steps_per_cpu_s": median(r[1] for r in rl_rates),
        "ratio": median(t[0] / r[0] for r, t in zip(raw_rates, rl_rates)),
        "cpu_ratio": median(t[1] / r[1] for r, t in zip(raw_rates, rl_rates)),
        "round_ratios": [round(t[0] / r[0], 3) for r, t in zip(raw_rates, rl_rates)],
        "overhead_us_per_step": round(overhead, 1),
        "overhead_over_raw_step": round(overhead / (1e6 / median(r[0] for r in raw_rates)), 4),
    }))


if __name__ == "__main__":
    main()
