"""ManiSkill3 tasks as TorchRL environments.

:class:`ManiSkillEnv` drives a ManiSkill3 environment directly (no numpy round trip: ManiSkill
already returns torch tensors) and exposes it as a TorchRL :class:`~torchrl.envs.EnvBase`.

- CPU physics with ``num_envs=1`` gives an unbatched env (``batch_size=[]``); GPU-parallel
  physics (``num_envs>1``) gives ``batch_size=[num_envs]`` with partial resets.
- ``observation`` is a tensor for ``obs_mode="state"`` and a nested TensorDict for
  ``state_dict`` and ``rgbd`` (every camera under ``sensor_data``).
- Every transition carries ``reward``, ``done``/``terminated``/``truncated``, ``success``
  (ManiSkill's ``info["success"]``) and ``instruction``: an int index into the suite's
  instruction table, constant for an env, so no Python string enters the hot path.
- A reset TensorDict may carry ``episode_seed`` (int64, one per env) to reset ManiSkill with
  that seed, which is how fixed evaluation and demonstration seeds are replayed.

Example:
    >>> from topic_rl.envs import ManiSkillEnv
    >>> env = ManiSkillEnv("PickCube-v1", control_mode="pd_joint_pos", max_episode_steps=100)
    >>> td = env.rollout(10)
    >>> td["next", "success"].shape
    torch.Size([10, 1])
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from tensordict import LazyStackedTensorDict, TensorDict, TensorDictBase, is_tensor_collection
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase
from torchrl.envs.utils import _make_compatible_policy

import topic_rl.envs.vulkan  # noqa: F401  (sets up Vulkan before sapien loads)

OBS_MODES = ("state", "state_dict", "rgbd", "rgb", "depth")


def _spec_for(value: torch.Tensor, shape: torch.Size, device) -> Any:
    if value.dtype == torch.bool:
        return Categorical(2, shape=shape, dtype=torch.bool, device=device)
    if value.dtype == torch.uint8:
        return Bounded(0, 255, shape=shape, dtype=torch.uint8, device=device)
    return Unbounded(shape=shape, dtype=value.dtype, device=device)


def _obs_spec(obs: Any, batch: torch.Size, device) -> Any:
    """Spec of one observation from a sample; ``obs`` has ManiSkill's leading env dim."""
    if isinstance(obs, Mapping):
        return Composite(
            {k: _obs_spec(v, batch, device) for k, v in obs.items()}, shape=batch, device=device
        )
    return _spec_for(obs, batch + obs.shape[1:], device)


def _to_td(obs: Any, batch_size: torch.Size, batched: bool) -> Any:
    if isinstance(obs, Mapping):
        return TensorDict._new_unsafe(
            {k: _to_td(v, batch_size, batched) for k, v in obs.items()}, batch_size=batch_size
        )
    return obs if batched else obs[0]


def _stack_steps(steps: list, dim: int) -> TensorDictBase | None:
    """The rollout's step TensorDicts stacked along ``dim`` into one TensorDict, the result of
    ``torch.stack`` (and of TorchRL's ``maybe_dense_stack``) on them, built from their entries
    directly: every step of this env has the same keys and shapes, which tensordict's stack
    re-checks item by item at every rollout. ``None`` where a step differs
    (a policy output present at some steps only, a non-tensor entry): then tensordict stacks."""
    first = steps[0]
    if type(first) is not TensorDict:
        return None
    keys = first._tensordict.keys()
    out = {}
    for key, value in first._tensordict.items():
        try:
            values = [step._tensordict[key] for step in steps]
        except (KeyError, AttributeError):
            return None
        if type(value) is TensorDict:
            value = _stack_steps(values, dim)
            if value is None:
                return None
        elif isinstance(value, torch.Tensor) and not is_tensor_collection(value):
            value = torch.stack(values, dim)
        else:
            return None
        out[key] = value
    if any(step._tensordict.keys() != keys for step in steps):
        return None
    batch_size = first.batch_size[:dim] + (len(steps),) + first.batch_size[dim:]
    return TensorDict._new_unsafe(out, batch_size=batch_size, device=first.device)


class ManiSkillEnv(EnvBase):
    """A ManiSkill3 task as a TorchRL environment.

    Args:
        env_id: ManiSkill environment id, e.g. ``"PickCube-v1"``.

    Keyword Args:
        obs_mode: ``"state"`` (flat vector), ``"state_dict"`` (nested TensorDict) or a camera
            mode (``"rgbd"``, ``"rgb"``, ``"depth"``: nested, every camera).
        control_mode: ManiSkill controller, e.g. ``"pd_joint_pos"`` or ``"pd_ee_delta_pose"``.
        num_envs: number of parallel sub-environments. ``1`` on CPU physics gives an unbatched
            env; ``>1`` needs GPU physics (``sim_backend="gpu"``).
        sim_backend: ``"cpu"``, ``"gpu"`` or ``"auto"`` (GPU when ``num_envs > 1``).
        max_episode_steps: time limit; ``None`` keeps the task's registered limit.
        instruction: index of this task's instruction in the suite's instruction table.
        num_instructions: size of that table (the spec's upper bound).
        render_mode: ManiSkill render mode (``"rgb_array"`` to record videos).
        action_dim: width of the suite's shared action space. A task whose controller has
            fewer dimensions (e.g. ``panda_stick`` has no gripper) ignores the trailing ones.
        reset_seeds: episode seeds that successive resets use, in order (one per
            sub-environment reset); a reset past the end raises. How fixed evaluation seeds
            reach the workers of a ``ParallelEnv``, which forwards no ``episode_seed`` entry.
        reset_instructions: the ``instruction`` of each of those episodes (as many as
            ``reset_seeds``): an evaluation that words each episode differently.
        env_kwargs: extra keyword arguments for ``gym.make``.
    """

    def __init__(
        self,
        env_id: str,
        *,
        obs_mode: str = "state",
        control_mode: str = "pd_joint_pos",
        num_envs: int = 1,
        sim_backend: str = "auto",
        max_episode_steps: int | None = None,
        instruction: int = 0,
        num_instructions: int = 1,
        render_mode: str | None = None,
        action_dim: int | None = None,
        reset_seeds: Sequence[int] | None = None,
        reset_instructions: Sequence[int] | None = None,
        env_kwargs: dict | None = None,
    ) -> None:
        import gymnasium as gym
        import mani_skill.envs  # noqa: F401  (registers the tasks)

        import topic_rl.envs.tasks  # noqa: F401  (registers the project's own tasks)

        if obs_mode not in OBS_MODES:
            raise ValueError(f"obs_mode={obs_mode!r} is not one of {OBS_MODES}")
        if sim_backend == "auto":
            sim_backend = "gpu" if num_envs > 1 else "cpu"
        if sim_backend == "cpu" and num_envs != 1:
            raise ValueError(
                f"num_envs={num_envs} needs GPU physics (sim_backend='gpu'); on CPU use "
                "num_envs=1 and topic_rl.envs.make_parallel_env for several processes"
            )
        if not 0 <= instruction < num_instructions:
            raise ValueError(f"instruction={instruction} outside [0, {num_instructions})")
        if env_id not in gym.registry:
            raise ValueError(f"unknown ManiSkill task {env_id!r}; registered Panda tasks include "
                             "PickCube-v1, StackCube-v1, PushCube-v1 (see docs/tasks.md)")
        kwargs = dict(
            obs_mode=obs_mode,
            control_mode=control_mode,
            num_envs=num_envs,
            sim_backend=sim_backend,
            render_mode=render_mode,
            # ManiSkill asks for a CUDA renderer unless told otherwise, and warns at every env
            # start where none exists: say which one this machine has
            render_backend="gpu" if torch.cuda.is_available() else "cpu",
        )
        kwargs.update(env_kwargs or {})
        if max_episode_steps is not None:
            kwargs["max_episode_steps"] = max_episode_steps
        self._env = gym.make(env_id, **kwargs)
        base = self._env.unwrapped
        self._batched = num_envs > 1
        device = torch.device(base.device)
        batch_size = torch.Size([num_envs]) if self._batched else torch.Size([])
        super().__init__(device=device, batch_size=batch_size)
        self.env_id = env_id
        self.obs_mode = obs_mode
        self.control_mode = control_mode
        self.num_envs = num_envs
        self.max_episode_steps = max_episode_steps or gym.registry[env_id].max_episode_steps
        self._instruction = torch.full(batch_size, instruction, dtype=torch.int64, device=device)
        self._pending_seed: int | None = None
        self._reset_seeds = list(reset_seeds) if reset_seeds is not None else None
        self._next_reset_seed = 0
        if reset_instructions is not None:
            if self._reset_seeds is None or len(reset_instructions) != len(self._reset_seeds):
                raise ValueError("reset_instructions needs reset_seeds of the same length (one "
                                 f"instruction per episode), got {len(reset_instructions)} for "
                                 f"{None if reset_seeds is None else len(reset_seeds)} seeds")
            bad = [i for i in reset_instructions if not 0 <= i < num_instructions]
            if bad:
                raise ValueError(f"reset_instructions {bad} outside [0, {num_instructions})")
        self._reset_instructions = None if reset_instructions is None else list(reset_instructions)

        obs, _ = self._env.reset(seed=0)
        space = base.single_action_space
        self.native_action_dim = int(space.shape[-1])
        width = action_dim or self.native_action_dim
        if width < self.native_action_dim:
            raise ValueError(
                f"{env_id} with {control_mode} has {self.native_action_dim} action dims, more "
                f"than the suite's action_dim={action_dim}: raise action_dim in the suite file"
            )
        pad = width - self.native_action_dim
        low = torch.cat([torch.as_tensor(space.low), -torch.ones(pad)]).to(device)
        high = torch.cat([torch.as_tensor(space.high), torch.ones(pad)]).to(device)
        self.action_spec = Bounded(
            low.expand(batch_size + (width,)),
            high.expand(batch_size + (width,)),
            shape=batch_size + (width,),
            dtype=torch.float32,
            device=device,
        )
        # rand_action's bounds, read once: a spec lookup costs more than the draw
        self._action_low = self.action_spec.space.low
        self._action_range = self.action_spec.space.high - self._action_low
        self._flag_shape = batch_size + (1,)
        flag = Categorical(2, shape=self._flag_shape, dtype=torch.bool, device=device)
        self.observation_spec = Composite(
            observation=_obs_spec(obs, batch_size, device),
            instruction=Categorical(num_instructions, shape=batch_size, dtype=torch.int64, device=device),
            # the task's success at this step (ManiSkill's info["success"]); not a done flag
            success=flag.clone(),
            shape=batch_size,
            device=device,
        )
        self.reward_spec = Unbounded(shape=batch_size + (1,), dtype=torch.float32, device=device)
        self.done_spec = Composite(
            done=flag.clone(), terminated=flag.clone(), truncated=flag.clone(),
            shape=batch_size, device=device,
        )

    # ----------------------------------------------------------------------------- helpers
    @property
    def maniskill_env(self):
        """The underlying ManiSkill (gymnasium) environment."""
        return self._env

    @property
    def base_env(self):
        """The unwrapped ManiSkill ``BaseEnv``."""
        return self._env.unwrapped

    def _flags(self, terminated: torch.Tensor, truncated: torch.Tensor, success: torch.Tensor):
        # ManiSkill's flags are [num_envs] bool tensors: on one env that is already the spec's
        # shape (1,), so no reshape is paid on the step path
        shape = self._flag_shape
        if terminated.shape != shape:
            terminated = terminated.reshape(shape)
        if truncated.shape != shape:
            truncated = truncated.reshape(shape)
        if success.shape != shape:
            success = success.reshape(shape)
        if success.dtype is not torch.bool:
            success = success.to(torch.bool)
        return {
            "terminated": terminated,
            "truncated": truncated,
            "done": terminated | truncated,
            "success": success,
        }

    def _pack(self, obs: Any, extra: dict) -> TensorDictBase:
        # every value is already on self.device with the env's batch shape: skip the checks
        return TensorDict._new_unsafe(
            {"observation": _to_td(obs, self.batch_size, self._batched),
             "instruction": self._instruction, **extra},
            batch_size=self.batch_size,
            device=self.device,
        )

    # -------------------------------------------------------------------------- EnvBase API
    def _take_reset_seeds(self, n: int) -> list[int] | None:
        if self._reset_seeds is None:
            return None
        i = self._next_reset_seed
        if i + n > len(self._reset_seeds):
            raise RuntimeError(
                f"{self.env_id}: reset_seeds exhausted after {len(self._reset_seeds)} episode "
                "seeds; give as many seeds as episodes will be reset"
            )
        self._next_reset_seed = i + n
        if self._reset_instructions is not None:  # these episodes' wordings
            self._episode_instructions = self._reset_instructions[i : i + n]
        return self._reset_seeds[i : i + n]

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        seeds: list[int] | None = None  # one per sub-environment being reset
        idx = None
        if tensordict is not None:
            reset_mask = tensordict.get("_reset", None)
            if self._batched and reset_mask is not None:
                idx = reset_mask.reshape(self.num_envs).nonzero().squeeze(-1)
            if "episode_seed" in tensordict.keys():
                seeds = tensordict.get("episode_seed").reshape(-1).tolist()
                if idx is not None:
                    seeds = [seeds[i] for i in idx.tolist()]
        if seeds is None:
            seeds = self._take_reset_seeds(self.num_envs if idx is None else len(idx))
            if self._reset_instructions is not None:
                words = torch.as_tensor(self._episode_instructions, dtype=torch.int64, device=self.device)
                if not self._batched:
                    self._instruction = words[0]
                elif idx is None:
                    self._instruction = words
                else:
                    self._instruction = self._instruction.clone()
                    self._instruction[idx] = words
        seed: Any = None
        options: dict = {}
        if idx is not None:
            options["env_idx"] = idx
        if seeds is not None:
            if not self._batched:
                seed = seeds[0]
            elif idx is None:
                seed = seeds
            else:
                # ManiSkill takes a full list on a partial reset: keep the others' seeds
                full = [int(x) for x in self.base_env._episode_seed]
                for i, value in zip(idx.tolist(), seeds):
                    full[i] = int(value)
                seed = full
        elif self._pending_seed is not None:
            seed, self._pending_seed = self._pending_seed, None
        obs, info = self._env.reset(seed=seed, options=options)
        zeros = torch.zeros(self.batch_size + (1,), dtype=torch.bool, device=self.device)
        success = info.get("success")
        success = zeros if success is None else torch.as_tensor(success, device=self.device)
        return self._pack(obs, self._flags(zeros, zeros, success))

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action")
        if action.shape[-1] != self.native_action_dim:  # the suite's wider action space
            action = action[..., : self.native_action_dim]
        if not self._batched:
            action = action.unsqueeze(0)
        obs, reward, terminated, truncated, info = self._env.step(action)
        out = self._flags(terminated, truncated, info["success"])
        if reward.shape != self._flag_shape:
            reward = reward.reshape(self._flag_shape)
        out["reward"] = reward if reward.dtype is torch.float32 else reward.to(torch.float32)
        return self._pack(obs, out)

    def _step_proc_data(self, next_tensordict_out: TensorDictBase) -> TensorDictBase:
        # `_step` writes the reward and every done key at their specs' shapes (`_flags`), so
        # TorchRL's pass that reshapes the reward and completes missing done keys has nothing
        # to do; with `run_type_checks=True` it runs as usual.
        if self.run_type_checks:
            return super()._step_proc_data(next_tensordict_out)
        return next_tensordict_out

    # ------------------------------------------------------------------ the rollout step path
    # `rollout` and the collectors call `step_and_maybe_reset` at every step. TorchRL's generic
    # version walks its key trees (`_StepMDP`) and re-checks shapes and partial steps; this env
    # knows its keys (`_step` writes exactly its specs' entries), so it builds the next root in
    # one pass. Anything unusual (type checks on, a preset "next", partial steps, another device
    # or batch size, post-step hooks, a lazy stack) takes TorchRL's own path.
    _NOT_CARRIED = frozenset(("next", "done", "terminated", "truncated", "_reset", "reward"))

    @property
    def _step_mdp(self):
        if self.run_type_checks:
            return super()._step_mdp
        return self._next_root

    def _next_root(self, tensordict: TensorDictBase) -> TensorDictBase:
        """TorchRL's ``step_mdp`` (``exclude_action=False``, ``keep_other=True``) for this env's
        keys: the root entries but ``next``, the done flags and the reward, then ``next``'s
        entries but the reward (nested ones shallow-copied, as TorchRL does)."""
        if type(tensordict) is not TensorDict:
            return super()._step_mdp(tensordict)
        items = {}
        for source, skip in ((tensordict, self._NOT_CARRIED), (tensordict._get_str("next", None), ("reward",))):
            for key, value in source.items():
                if key not in skip:
                    items[key] = value.copy() if is_tensor_collection(value) else value
        return TensorDict._new_unsafe(items, batch_size=tensordict.batch_size, device=tensordict.device)

    def _step_and_maybe_reset(self, tensordict: TensorDictBase) -> tuple[TensorDictBase, TensorDictBase]:
        if (self.run_type_checks or type(tensordict) is not TensorDict or self._post_step_mdp_hooks is not None
                or tensordict.batch_size != self.batch_size or tensordict.device != self.device
                or "next" in tensordict.keys() or "_step" in tensordict.keys()):
            return super()._step_and_maybe_reset(tensordict)
        tensordict._set_str("next", self._step(tensordict), validated=True, inplace=False)
        return tensordict, self.maybe_reset(self._next_root(tensordict))

    def rollout(self, max_steps: int, policy=None, callback=None, *, auto_reset: bool = True,
                break_when_any_done: bool | None = None, tensordict: TensorDictBase | None = None,
                trust_policy: bool = False, **kwargs) -> TensorDictBase:
        """TorchRL's ``EnvBase.rollout``, the same arguments and the same result; with this env's
        plain options (no callback, ``actions``, ``out``, device casts, ``break_when_all_done``,
        type checks) the steps are stacked by ``_stack_steps``, TorchRL's own rollout otherwise."""
        # identity tests: an `actions` tensor or an `out` TensorDict must not be compared by value
        plain = all(v is None or v is False for v in kwargs.values())
        if not plain or callback is not None or self.run_type_checks:
            return super().rollout(max_steps, policy, callback, auto_reset=auto_reset, tensordict=tensordict,
                                   break_when_any_done=break_when_any_done, trust_policy=trust_policy, **kwargs)
        if policy is None:
            policy = self.rand_action
        else:
            policy = _make_compatible_policy(policy, self.observation_spec, env=self, fast_wrap=True,
                                             trust_policy=trust_policy)
        if auto_reset:
            tensordict = self.reset(tensordict)
        elif tensordict is None:
            raise RuntimeError("tensordict must be provided when auto_reset is False")
        else:
            tensordict = self.maybe_reset(tensordict)
        loop = dict(tensordict=tensordict, auto_cast_to_device=False, max_steps=max_steps, policy=policy,
                    policy_device=None, env_device=self.device, storing_device=None, callback=None)
        if break_when_any_done is None or break_when_any_done:
            steps = self._rollout_stop_early(break_when_any_done=True, break_when_all_done=False, **loop)
        else:
            steps = self._rollout_nonstop(**loop)
        dim = len(tensordict.batch_size)
        stacked = _stack_steps(steps, dim)
        if stacked is None:
            return LazyStackedTensorDict.maybe_dense_stack(steps, dim)
        return stacked

    def rand_action(self, tensordict: TensorDictBase | None = None) -> TensorDictBase:
        """Uniform random action within the controller's bounds (cheaper than spec.rand)."""
        if tensordict is None:
            tensordict = TensorDict(batch_size=self.batch_size, device=self.device)
        low = self._action_low
        action = low + self._action_range * torch.rand(low.shape, device=self.device)
        return tensordict.set("action", action)

    def _set_seed(self, seed: int | None) -> None:
        # the next reset seeds ManiSkill with it; later unseeded resets continue ManiSkill's
        # RNG streams, so within a process the sequence of episodes is fixed by this seed.
        # (ParallelEnv.set_seed gives each worker its own seed.)
        self._pending_seed = seed

    def render(self) -> torch.Tensor:
        """The current frame ``[H, W, 3]`` uint8 (needs ``render_mode="rgb_array"``)."""
        frame = self._env.render()
        if frame is None:
            raise RuntimeError(f"{self.env_id}: no frame; build the env with render_mode='rgb_array'")
        frame = torch.as_tensor(frame)
        return frame[0] if frame.dim() == 4 else frame

    def close(self, *, raise_if_closed: bool = True) -> None:
        env = getattr(self, "_env", None)
        if env is not None:
            env.close()
            self._env = None
        super().close(raise_if_closed=raise_if_closed)
