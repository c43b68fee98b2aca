"""Build TorchRL environments for suite tasks (single, or one process per core for CPU eval).

Example:
    >>> from topic_rl.envs import load_suite, make_env
    >>> suite = load_suite("envs/mini.yaml")
    >>> env = make_env(suite.tasks[0], suite)  # doctest: +SKIP
"""

from __future__ import annotations

import dataclasses
import functools

import torch
from torchrl.envs import EnvBase, ParallelEnv

from topic_rl.envs.keypose_env import MOTIONS, ExecutorConfig, KeyPoseEnv
from topic_rl.envs.maniskill import ManiSkillEnv
from topic_rl.envs.suite import Suite, TaskSpec


def make_env(
    task: TaskSpec,
    suite: Suite,
    *,
    num_envs: int = 1,
    sim_backend: str | None = None,
    render_mode: str | None = None,
    instruction_id: int | None = None,
    executor: ExecutorConfig | None = None,
    **overrides,
) -> EnvBase:
    """A :class:`ManiSkillEnv` with the task's controller, obs mode and episode limit.

    ``instruction_id`` selects a paraphrase (default: the task's main instruction).
    ``executor`` wraps it in a :class:`~topic_rl.envs.keypose_env.KeyPoseEnv` (actions are
    key poses), with the task's own executor settings (its suite entry's ``executor``) over
    it, and the controller its motion needs (``KeyPoseEnv``'s ``MOTIONS``: screw motions run on
    ``pd_joint_pos``). ``overrides`` replace any of ``obs_mode``, ``control_mode``,
    ``max_episode_steps``.
    """
    kwargs = dict(
        obs_mode=task.obs_mode,
        control_mode=task.control_mode,
        max_episode_steps=task.max_episode_steps,
    )
    kwargs.update(overrides)
    action_dim = suite.action_dim
    try:
        if executor is not None:
            executor = dataclasses.replace(executor, **dict(task.executor))
            if MOTIONS[executor.motion] != kwargs["control_mode"]:
                # the key-pose env has its own action spec: the suite's dense width does not apply
                kwargs["control_mode"], action_dim = MOTIONS[executor.motion], None
        env = ManiSkillEnv(
            task.env_id,
            num_envs=num_envs,
            sim_backend=sim_backend or ("gpu" if num_envs > 1 else suite.sim_backend),
            render_mode=render_mode,
            instruction=task.instruction_id if instruction_id is None else instruction_id,
            num_instructions=len(suite.instructions),
            action_dim=action_dim,
            env_kwargs=task.env_kwargs(),
            **kwargs,
        )
        if executor is None:
            return env
        return KeyPoseEnv(env, executor)
    except ValueError as err:  # name the suite file and task the bad value came from
        raise ValueError(f"{suite.path}: task {task.name}: {err}") from None


def _make_worker_env(task: TaskSpec, suite: Suite, kwargs: dict) -> ManiSkillEnv:
    # one thread per process: two processes with two threads each oversubscribe two cores
    torch.set_num_threads(1)
    return make_env(task, suite, **kwargs)


def make_parallel_env(
    task: TaskSpec, suite: Suite, num_workers: int = 2, reset_seeds: list[int] | None = None,
    **kwargs,
) -> EnvBase:
    """``num_workers`` CPU-physics copies of a task in subprocesses (TorchRL ``ParallelEnv``).

    ``reset_seeds`` are dealt to the workers in turn (worker ``w`` resets with seeds
    ``w, w + num_workers, ...``). With ``num_workers=1`` this returns a plain in-process env.
    """
    if num_workers <= 1:
        return make_env(task, suite, reset_seeds=reset_seeds, **kwargs)
    return ParallelEnv(num_workers, worker_env_fns(task, suite, num_workers, reset_seeds, **kwargs),
                       mp_start_method="spawn")


def worker_env_fns(task: TaskSpec, suite: Suite, num_workers: int,
                   reset_seeds: list[int] | None = None, **kwargs) -> list:
    """Picklable env constructors for ``num_workers`` workers, dealing ``reset_seeds`` (and
    ``reset_instructions``, one per seed, if given) out."""
    words = kwargs.pop("reset_instructions", None)

    def dealt(values, w):
        return None if values is None else list(values)[w::num_workers]

    return [
        functools.partial(_make_worker_env, task, suite,
                          {**kwargs, "reset_seeds": dealt(reset_seeds, w),
                           **({"reset_instructions": dealt(words, w)} if words is not None else {})})
        for w in range(num_workers)
    ]
