"""Motion-planning demo solutions for ManiSkill3 tasks that ManiSkill does not solve (or solves
with a broken planner call).

Each ``solve(env, seed=None, debug=False, vis=False)`` follows the contract of ManiSkill's own
``mani_skill/examples/motionplanning/panda/solutions``: it resets ``env`` with ``seed``, plans
and executes a demo with mplib through ManiSkill's motion-planning solvers, and returns the last
``env.step`` tuple (whose info holds ``"success"``), or ``-1`` when planning fails. Create the
env with ``obs_mode="none"``, ``control_mode="pd_joint_pos"``, ``sim_backend="cpu"`` and a
``max_episode_steps`` above the task default (see each module). Planning helpers shared by
the solutions (straight-line plan chains, step-size retries, the corrected stick solver) live
in :mod:`topic_rl.envs.solutions._planning`.

Importing this package imports its parent ``topic_rl.envs`` first, which configures the Vulkan
device before any module here imports sapien or mani_skill.

Example:
    >>> import gymnasium as gym
    >>> from topic_rl.envs.solutions import SOLUTIONS
    >>> env = gym.make("PokeCube-v1", obs_mode="none", control_mode="pd_joint_pos",
    ...                sim_backend="cpu", render_mode="rgb_array", max_episode_steps=250)
    >>> res = SOLUTIONS["PokeCube-v1"](env, seed=0)  # doctest: +SKIP
    >>> res != -1 and bool(res[-1]["success"])  # doctest: +SKIP
    True
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from topic_rl.envs.solutions import draw_svg, draw_triangle, poke_cube, roll_ball, unstack_cube


def peg_insertion_side_goal(env, seed=None, debug=False, vis=False):
    """PegInsertionSideGoal-v1 (ManiSkill's task with one more observation entry): ManiSkill's
    own PegInsertionSide planner, imported here so that mplib loads only when it plans."""
    from mani_skill.examples.motionplanning.panda.solutions.peg_insertion_side import solve

    return solve(env, seed=seed, debug=debug, vis=vis)


SOLUTIONS: dict[str, Callable[..., Any]] = {
    "PokeCube-v1": poke_cube.solve,
    "RollBall-v1": roll_ball.solve,
    "DrawTriangle-v1": draw_triangle.solve,
    "DrawSVG-v1": draw_svg.solve,
    "UnstackCube-v1": unstack_cube.solve,  # our own task (topic_rl.envs.tasks)
    "PegInsertionSideGoal-v1": peg_insertion_side_goal,  # ManiSkill's task, one more observation entry
}
"""Env id -> ``solve(env, seed=None, debug=False, vis=False)``."""

__all__ = ["SOLUTIONS"]
