"""Roll a chunk-predicting policy out on suite tasks and measure ``success_once``.

ManiSkill's evaluation conventions: fixed evaluation seeds disjoint from the demo seeds (the
suite's ``eval_seed`` range, repeat ``r`` using the ``r``-th block of ``eval_episodes``
seeds), the task's episode limit, and an episode counts as a success if it succeeds at any
step (ManiSkill ends an episode at its first success). ``num_workers`` episodes run at once,
on one process each (``backend="parallel"``, TorchRL ``ParallelEnv``) or side by side in this
process (``"serial"``, ``SerialEnv``; the recipes' default on 2 cores), the policy's forward
pass batched across them.

Chunk execution (:class:`ChunkExecutor`): the policy predicts ``H`` actions; either the
first ``steps_per_chunk`` of them are executed before the next query (receding horizon), or
the policy is queried every step and the predictions made for the current step are averaged
with ACT's exponential weights, oldest first (``temporal_ensemble``).

Example:
    >>> from topic_rl.fsail.evaluator import EvalConfig, Evaluator  # doctest: +SKIP
    >>> evaluator = Evaluator(suite, EvalConfig(episodes=10, repeats=2))  # doctest: +SKIP
    >>> result = evaluator.evaluate(policy, suite.base_tasks)  # doctest: +SKIP
    >>> result["PickCube"]  # success rate of each repeat  # doctest: +SKIP
    tensor([0.8000, 0.9000])
"""

from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.envs import ParallelEnv, SerialEnv
from tqdm import tqdm

from topic_rl.envs.factory import worker_env_fns
from topic_rl.envs.suite import Suite, TaskSpec

INSTRUCTIONS = ("train", "paraphrase")


@dataclass
class EvalConfig:
    """How to evaluate. ``None`` takes the suite task's own value."""

    episodes: int | None = None
    repeats: int | None = None
    num_workers: int = 2
    steps_per_chunk: int | None = None  # receding horizon: actions executed per query (None: H)
    temporal_ensemble: bool = False
    ensemble_decay: float = 0.01  # ACT's m in exp(-m * i)
    action_key: str = "action_chunk"
    backend: str = "parallel"  # "parallel": one process per worker; "serial": all in this one
    video_dir: str | None = None  # record videos of the first episodes of each task here
    video_episodes: int = 1
    progress: bool = True
    action: str = "dense"  # "keypose": the policy's chunk is key poses, reached by KeyPoseEnv
    executor: dict | None = None  # ExecutorConfig fields (keypose)
    instructions: str = "train"  # "paraphrase": each episode worded by one of the task's eval_paraphrases

    def __post_init__(self):
        # checked here, not when the first episode starts (after a whole training run)
        if self.action not in ("dense", "keypose"):
            raise ValueError(f"eval.action must be 'dense' or 'keypose', got {self.action!r}")
        if self.action == "keypose" and self.temporal_ensemble:
            raise ValueError("eval.temporal_ensemble averages control actions step by step; key "
                             "poses are re-queried at each arrival: set eval.temporal_ensemble=false")
        self.executor_config()  # a bad executor field fails now
        if self.instructions not in INSTRUCTIONS:
            raise ValueError(f"eval.instructions must be one of {INSTRUCTIONS}, got {self.instructions!r}")
        if self.backend not in ("parallel", "serial"):
            raise ValueError(f"eval.backend must be 'parallel' or 'serial', got {self.backend!r}")
        for name in ("episodes", "repeats", "steps_per_chunk"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ValueError(f"eval.{name} must be at least 1 (or null: the suite's value), got {value}")
        if self.num_workers < 1:
            raise ValueError(f"eval.num_workers must be at least 1, got {self.num_workers}")

    def executor_config(self):
        """The :class:`~topic_rl.envs.keypose_env.ExecutorConfig` key poses are reached with
        (``None`` for dense actions)."""
        if self.action != "keypose":
            return None
        from topic_rl.envs.keypose_env import ExecutorConfig

        try:
            return ExecutorConfig(**(self.executor or {}))
        except TypeError as err:
            raise ValueError(f"eval.executor: {err} (fields: "
                             f"{sorted(ExecutorConfig.__dataclass_fields__)})") from None


class ChunkExecutor:
    """Turns ``[W, H, A]`` chunk predictions into one action per worker per step."""

    def __init__(self, workers: int, cfg: EvalConfig):
        self.cfg = cfg
        self.workers = workers
        self.queue: torch.Tensor | None = None  # receding horizon: [W, H, A] and position
        self.pos = torch.zeros(workers, dtype=torch.long)
        self.stride = 0
        self.history: torch.Tensor | None = None  # ensembling: [W, H(age), H, A]
        self.valid = torch.zeros(workers, 0, dtype=torch.bool)

    def reset(self, workers: torch.Tensor) -> None:
        """Forget the chunks of the workers whose episode just ended (bool mask ``[W]``)."""
        self.pos[workers] = 10**9  # forces a query
        if self.history is not None:
            self.valid[workers] = False

    def _query(self, policy, td: TensorDictBase) -> torch.Tensor:
        with torch.no_grad():
            return policy(td.clone(False))[self.cfg.action_key]

    def act(self, policy, td: TensorDictBase) -> torch.Tensor:
        """The action ``[W, A]`` each worker executes now."""
        if self.cfg.temporal_ensemble:
            return self._act_ensemble(policy, td)
        need = torch.ones(self.workers, dtype=torch.bool) if self.queue is None else self.pos >= self.stride
        if need.any():
            chunk = self._query(policy, td)
            if self.queue is None:
                self.queue = chunk.clone()
                self.stride = self.cfg.steps_per_chunk or chunk.shape[1]
                if not 0 < self.stride <= chunk.shape[1]:
                    raise ValueError(f"steps_per_chunk={self.stride} must be in [1, the policy's "
                                     f"horizon {chunk.shape[1]}]")
            self.queue[need] = chunk[need]
            self.pos[need] = 0
        action = self.queue[torch.arange(self.workers), self.pos]
        self.pos += 1
        return action

    def _act_ensemble(self, policy, td: TensorDictBase) -> torch.Tensor:
        chunk = self._query(policy, td)  # [W, H, A]
        w, h, _ = chunk.shape
        if self.history is None:
            self.history = chunk.new_zeros(w, h, *chunk.shape[1:])
            self.valid = torch.zeros(w, h, dtype=torch.bool)
        # age 0 = the newest prediction; a prediction of age j covers now at its index j
        self.history = torch.roll(self.history, 1, dims=1)
        self.valid = torch.roll(self.valid, 1, dims=1)
        self.history[:, 0], self.valid[:, 0] = chunk, True
        ages = torch.arange(h)
        now = self.history[:, ages, ages]  # [W, H(age), A]
        # ACT weights exp(-m * i), i = 0 for the oldest prediction
        weights = torch.exp(-self.cfg.ensemble_decay * (h - 1 - ages).float()).expand(w, h) * self.valid
        return (now * weights.unsqueeze(-1)).sum(1) / weights.sum(1, keepdim=True)


class Evaluator:
    """Evaluate policies on a suite's tasks (see module docstring)."""

    def __init__(self, suite: Suite, cfg: EvalConfig | None = None):
        self.suite = suite
        self.cfg = cfg or EvalConfig()

    def instruction_of(self, task: TaskSpec, seed: int) -> int:
        """The instruction an episode is worded with: the training one, or (``instructions=
        "paraphrase"``) one of the task's held-out ``eval_paraphrases``, in turn by seed."""
        if self.cfg.instructions == "train":
            return task.instruction_id
        if not task.eval_paraphrase_ids:
            raise ValueError(f"{self.suite.path}: task {task.name} has no eval_paraphrases, which "
                             "eval.instructions=paraphrase words its episodes with: add some to the suite file")
        ids = task.eval_paraphrase_ids
        return ids[(seed - task.eval_seed) % len(ids)]

    def seeds(self, task: TaskSpec, repeat: int) -> list[int]:
        n = self.cfg.episodes or task.eval_episodes
        start = task.eval_seed + repeat * n
        if start + n > task.eval_seeds.stop:
            raise ValueError(f"{self.suite.path}: task {task.name}: {n} episodes x repeat "
                             f"{repeat} run past its {len(task.eval_seeds)} evaluation seeds")
        return list(range(start, start + n))

    def run_episodes(self, policy, task: TaskSpec, seeds: list[int], identify=None) -> torch.Tensor:
        """``success_once`` (bool ``[len(seeds)]``, in seed order) of the policy on ``seeds``.

        ``identify`` (a strategy's :meth:`~topic_rl.continual.base.Strategy.identify`) is
        asked at every episode's start which task it takes the episode for; the answers, in
        seed order, are in ``self.picks`` afterwards: ``[(seed, instruction, task, ambiguous)]``.

        An ``nn.Module`` policy acts in eval mode (no training-time observation noise or
        dropout) and gets its own modes back afterwards. A stochastic policy (a diffusion
        head) draws from torch's RNG seeded by the first seed, so the same call (same seeds,
        workers and backend) gives the same results; the caller's RNG states are restored
        afterwards.
        """
        with eval_mode(policy), seeded_draws(policy, seeds[0] if seeds else 0):
            return self._run_episodes(policy, task, seeds, identify)

    def _run_episodes(self, policy, task: TaskSpec, seeds: list[int], identify=None) -> torch.Tensor:
        workers = max(1, min(self.cfg.num_workers, len(seeds)))
        words = [self.instruction_of(task, s) for s in seeds]
        extra = {"reset_instructions": words} if self.cfg.instructions != "train" else {}
        fns = worker_env_fns(task, self.suite, workers, seeds, executor=self.cfg.executor_config(), **extra)
        picks: list = [None] * len(seeds)

        def ask(rows: torch.Tensor, td: TensorDictBase) -> None:  # which task each new episode is taken for
            answers = None if identify is None else identify(td)
            if answers is None:  # a method that picks no task
                return
            for w, (name, ambiguous) in zip(rows.tolist(), answers):
                i = w + int(episode[w]) * workers
                picks[i] = (seeds[i], words[i], name, ambiguous)
        serial = workers == 1 or self.cfg.backend == "serial"
        tic = time.perf_counter()
        # torchrl's batched envs (and the in-process worker envs) reset this process's torch
        # thread count; training after an evaluation must run as configured: with more
        # threads, CPU backward passes are no longer bit-reproducible run to run
        threads = torch.get_num_threads()
        env = SerialEnv(workers, fns) if serial else ParallelEnv(workers, fns, mp_start_method="spawn")
        self.steps = 0  # env steps taken (all workers), for throughput figures
        results = torch.zeros(len(seeds), dtype=torch.bool)
        # worker w plays seeds w, w + W, ...: its k-th episode is seed index w + k * W
        episode = torch.zeros(workers, dtype=torch.long)
        todo = torch.tensor([math.ceil((len(seeds) - w) / workers) for w in range(workers)])
        active = todo > 0
        succeeded = torch.zeros(workers, dtype=torch.bool)
        executor = ChunkExecutor(workers, self.cfg)
        bar = tqdm(total=len(seeds), desc=f"eval {task.name}", unit="ep",
                   disable=not self.cfg.progress, leave=False)
        try:
            td = env.reset()
            self.startup_s = time.perf_counter() - tic  # env start-up + first reset
            ask(active.nonzero().flatten(), td[active])
            while active.any():
                td.set("action", executor.act(policy, td))
                td.set("_step", active.clone())
                nxt = env.step(td).get("next")
                if "inner_steps" in nxt.keys():  # key poses: every control step they took
                    self.steps += int(nxt["inner_steps"].reshape(workers)[active].sum())
                else:
                    self.steps += int(active.sum())
                succeeded |= nxt["success"].reshape(workers) & active
                ended = nxt["done"].reshape(workers) & active
                td = _carry(td, nxt, active)
                if ended.any():
                    for w in ended.nonzero().flatten().tolist():
                        results[w + episode[w] * workers] = succeeded[w]
                        episode[w] += 1
                        bar.update(1)
                    succeeded[ended] = False
                    more = ended & (episode < todo)
                    active &= ~(ended & ~more)
                    if more.any():
                        reset = env.reset(td.clone(False).set("_reset", more.unsqueeze(-1)))
                        td[more] = reset[more]
                        ask(more.nonzero().flatten(), td[more])
                    executor.reset(ended)
        finally:
            bar.close()
            env.close()
            torch.set_num_threads(threads)
        self.picks = picks if any(p is not None for p in picks) else []
        return results

    def play_episode(self, policy, task: TaskSpec, seed: int, on_step=None,
                     render: bool = False) -> bool:
        """Play the episode :meth:`run_episodes` plays for ``seed`` alone, in this process,
        calling ``on_step(td, env)`` on the reset state and on every step's ``next``
        TensorDict (``render``: the env renders, ``env.render()`` gives the frame); returns
        its success. The TensorDict is used on afterwards (it gets the ``action``): clone what
        you keep."""
        from topic_rl.envs.factory import make_env

        env = make_env(task, self.suite, render_mode="rgb_array" if render else None,
                       executor=self.cfg.executor_config(), instruction_id=self.instruction_of(task, seed))
        executor = ChunkExecutor(1, self.cfg)
        success = False

        def observe(td):
            if on_step is not None:
                on_step(td, env)

        try:
            with eval_mode(policy), seeded_draws(policy, seed):  # as run_episodes([seed]) draws
                td = env.reset(TensorDict({"episode_seed": torch.tensor(seed)}, batch_size=[]))
                observe(td)
                while True:
                    action = executor.act(policy, td.unsqueeze(0))[0]
                    nxt = env.step(td.set("action", action))["next"]
                    observe(nxt)
                    success |= bool(nxt["success"])
                    if bool(nxt["done"]):
                        return success
                    td = nxt
        finally:
            env.close()

    def record_video(self, policy, task: TaskSpec, seed: int, path) -> bool:
        """Play one episode with rendering and write it as an mp4; returns its success.

        The episode is the one :meth:`run_episodes` plays for ``seed`` alone.
        """
        import imageio.v2 as imageio

        frames = []
        success = self.play_episode(policy, task, seed, lambda td, env: frames.append(env.render().numpy()),
                                    render=True)
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        imageio.mimsave(path, frames, fps=20)
        return success

    def evaluate(self, policy, tasks, identify=None) -> TensorDict:
        """Success rate per repeat for each task: ``{task name: [repeats]}``.

        With ``identify`` (see :meth:`run_episodes`), ``self.lookup`` holds afterwards, per
        task, how often the strategy took its episodes for it (``accuracy``), what it took
        them for (``picked``: task -> episodes) and how many picks were ambiguous.

        All repeats of a task run on one set of envs (started once per task). With
        ``video_dir`` set, the first ``video_episodes`` evaluation episodes of each task are
        also recorded there (``<task>_seed<seed>.mp4``).
        """
        out, self.lookup = {}, {}
        for task in tasks:
            if self.cfg.video_dir:
                for seed in self.seeds(task, 0)[: self.cfg.video_episodes]:
                    self.record_video(policy, task, seed, Path(self.cfg.video_dir) / f"{task.name}_seed{seed}.mp4")
            repeats = self.cfg.repeats or task.eval_repeats
            seeds = [s for r in range(repeats) for s in self.seeds(task, r)]
            success = self.run_episodes(policy, task, seeds, identify).float()
            out[task.name] = success.reshape(repeats, -1).mean(-1)
            if self.picks:
                names = [p[2] for p in self.picks]
                self.lookup[task.name] = {
                    "accuracy": sum(n == task.name for n in names) / len(names),
                    "picked": {n: names.count(n) for n in sorted(set(names))},
                    "ambiguous": sum(p[3] for p in self.picks),
                    "episodes": [list(p) for p in self.picks]}  # [seed, instruction, task, ambiguous]
        return TensorDict(out, batch_size=[])


@contextlib.contextmanager
def eval_mode(policy):
    """``policy`` (an ``nn.Module``; anything else is left as it is) in eval mode for a rollout,
    each submodule's own mode restored afterwards."""
    if not isinstance(policy, nn.Module):
        yield policy
        return
    modes = [(m, m.training) for m in policy.modules()]
    policy.eval()
    try:
        yield policy
    finally:
        for module, training in modes:
            module.training = training


@contextlib.contextmanager
def seeded_draws(policy, seed: int):
    """Seed the RNGs ``policy`` draws from with ``seed``, restoring every state it touches
    afterwards. For an ``nn.Module`` on CPU or CUDA: the CPU generator and those of the CUDA
    devices holding its parameters or buffers, other devices left alone. Anything else (a
    callable, another accelerator): ``torch.manual_seed``, with every CUDA device forked."""
    tensors = [*policy.parameters(), *policy.buffers()] if isinstance(policy, nn.Module) else None
    kinds = {t.device.type for t in tensors} if tensors is not None else {"unknown"}
    if kinds <= {"cpu", "cuda"}:
        cuda = sorted({t.device.index for t in tensors if t.device.type == "cuda"})
        with torch.random.fork_rng(devices=cuda):
            torch.default_generator.manual_seed(seed)
            for index in cuda:
                torch.cuda.default_generators[index].manual_seed(seed)
            yield
        return
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        yield


def _carry(td: TensorDictBase, nxt: TensorDictBase, active: torch.Tensor) -> TensorDictBase:
    """The next root TensorDict: observations of the workers that stepped, the rest as they were."""
    out = td.exclude("action", "_step")
    keys = [k for k in out.keys(True, True) if k in nxt.keys(True, True)]
    for key in keys:
        value = out.get(key).clone()
        value[active] = nxt.get(key)[active]
        out.set(key, value)
    return out
