"""The FSAIL protocol's data side: sessions one at a time, earlier data locked away.

:class:`FSAILStream` yields :class:`Session` 0 (every base task, full demos) and sessions
1..T (one new incremental task each, ``shots`` demos drawn by seed from the suite's fixed
pool). Moving to session t locks every earlier partition (reads raise
:class:`~topic_rl.data.buffers.PartitionLockedError`), so a strategy sees only the current
session's data. The one exemption is a declared, bounded :class:`ReplayMemory`: before a
session is locked the stream copies ``memory_per_task`` of each of its tasks' demos into it
(drawn by seed), and the memory refuses to hold more.

``access="joint"`` declares the oracle reference (the ``joint`` upper bound): nothing is
locked and :attr:`Session.seen_partitions` holds every session so far. It is not a continual
method and its results are labelled as such.

Every session's batches come from a generator seeded by ``(seed, session)``, so a run
resumed at session t draws the batches an uninterrupted run would have drawn.

Example:
    >>> from topic_rl.fsail.stream import FSAILStream  # doctest: +SKIP
    >>> stream = FSAILStream(suite, shots=1, seed=0)  # doctest: +SKIP
    >>> for session in stream:  # doctest: +SKIP
    ...     batch = session.partition.sample(256)
    ...     [t.name for t in session.seen_tasks]
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field

import torch
from tensordict import LazyStackedTensorDict, TensorDictBase

from topic_rl.data.buffers import (
    WORDINGS,
    ActionTargets,
    PartitionLockedError,
    SessionPartition,
    SessionReplayBuffers,
    TaskReplayBuffer,
    select_episodes,
    session_demos,
    session_tasks,
    wording_ids,
)
from topic_rl.envs.suite import Suite, TaskSpec


def _generator(seed: int, session: int, salt: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(int(seed) * 1_000_003 + int(session) * 101 + salt)


class MemoryBoundError(ValueError):
    """A replay memory asked to hold more demos of a task than it declared."""


class ReplayMemory:
    """The replay baseline's declared memory: at most ``per_task`` demos of each earlier task.

    Holds one :class:`~topic_rl.data.buffers.TaskReplayBuffer` per stored task; its
    :meth:`state_dict` is which episodes of which session were kept (the data itself is
    rebuilt from the demo cache on resume).
    """

    def __init__(self, per_task: int, *, horizon: int, action_dim: int | None, seed: int = 0, wordings=None):
        if per_task < 1:
            raise ValueError(f"a replay memory must hold at least 1 demo per task, got {per_task}")
        self.per_task = per_task
        self.horizon, self.action_dim, self.seed = horizon, action_dim, seed
        self.wordings = wordings or (lambda task: task.instruction_id)  # task -> its instruction index(es)
        self._tasks: dict[str, TaskReplayBuffer] = {}
        self.kept: dict[str, dict] = {}  # task -> {"session": s, "episodes": [...]}
        self._generator = _generator(seed, 0, salt=7)

    def add(self, task: TaskSpec, session: int, demos: TensorDictBase, episodes: list[int]) -> None:
        if len(episodes) > self.per_task:
            raise MemoryBoundError(f"task {task.name}: {len(episodes)} demos exceed the declared "
                                   f"memory of {self.per_task} per task")
        if task.name in self._tasks:
            raise MemoryBoundError(f"task {task.name} is already in the replay memory")
        self._tasks[task.name] = TaskReplayBuffer(
            select_episodes(demos, episodes), horizon=self.horizon, instruction=self.wordings(task),
            action_dim=self.action_dim, name=task.name, generator=self._generator,
            keyframe_rule=task.keyframes)
        self.kept[task.name] = {"session": session, "episodes": list(episodes)}

    @property
    def task_names(self) -> tuple[str, ...]:
        return tuple(self._tasks)

    @property
    def generator(self) -> torch.Generator:
        """The generator every stored task draws its batches from."""
        return self._generator

    def reseed(self, generator: torch.Generator) -> None:
        """Draw the next batches from ``generator`` (the stream reseeds it every session)."""
        self._generator.set_state(generator.get_state())

    def num_episodes(self) -> dict[str, int]:
        return {k: b.num_episodes for k, b in self._tasks.items()}

    def __len__(self) -> int:
        return len(self._tasks)

    def sample(self, batch_size: int) -> LazyStackedTensorDict:
        """A batch balanced over the stored tasks, as :meth:`SessionPartition.sample`."""
        return SessionPartition(-1, self._tasks).sample(batch_size)

    def state_dict(self) -> dict:
        return {"per_task": self.per_task, "kept": {k: dict(v) for k, v in self.kept.items()},
                "generator": self._generator.get_state()}


@dataclass
class Session:
    """What a strategy may see in one session."""

    index: int
    new_tasks: tuple[TaskSpec, ...]
    seen_tasks: tuple[TaskSpec, ...]
    partition: SessionPartition
    memory: ReplayMemory | None = None
    seen_partitions: tuple[SessionPartition, ...] = field(default_factory=tuple)  # joint only


class FSAILStream:
    """Sessions 0..T of a suite (see module docstring).

    Args:
        suite: the FSAIL suite.
        shots: demos per incremental task (one of ``suite.shots``, usually 1 or 5).
        seed: draws the shots, the memory's demos and every batch.
        horizon: action-chunk length H of the buffers, or their
            :class:`~topic_rl.data.buffers.ActionTargets` (key poses or chunks).
        memory_per_task: declared replay memory (0: none).
        access: ``"continual"`` (the FSAIL rule) or ``"joint"`` (oracle reference).
        root: demo cache (default ``$TOPIC_RL_CACHE``).
        wordings: what a task's samples are worded with: ``"instruction"`` (its instruction)
            or ``"paraphrases"`` (each sample one of its instruction and suite paraphrases,
            never its ``eval_paraphrases``), in its session, its replay memory and the joint
            reference alike.
    """

    def __init__(self, suite: Suite, shots: int, *, seed: int = 0, horizon: int | ActionTargets = 8,
                 memory_per_task: int = 0, access: str = "continual", root=None,
                 wordings: str = "instruction"):
        if wordings not in WORDINGS:
            raise ValueError(f"wordings must be one of {WORDINGS}, got {wordings!r}")
        self.wordings = wordings
        if suite.shots and shots not in suite.shots:
            raise ValueError(f"{suite.path}: shots={shots} is not one of the suite's {suite.shots}")
        if access not in ("continual", "joint"):
            raise ValueError(f"access must be 'continual' or 'joint', got {access!r}")
        if access == "joint" and memory_per_task:
            raise ValueError("the joint reference sees all data; it takes no replay memory")
        self.suite, self.shots, self.seed, self.access, self.root = suite, shots, seed, access, root
        self.buffers = SessionReplayBuffers(horizon=horizon, action_dim=suite.action_dim, seed=seed)
        self.memory = (ReplayMemory(memory_per_task, horizon=horizon, action_dim=suite.action_dim,
                                    seed=seed, wordings=self.wording_ids) if memory_per_task else None)
        self.current: int | None = None

    def wording_ids(self, task: TaskSpec) -> int | tuple[int, ...]:
        """The instruction index(es) ``task``'s samples are worded with (``wordings``)."""
        return wording_ids(task, self.wordings)

    @property
    def num_sessions(self) -> int:
        return len(self.suite.incremental_tasks) + 1

    def tasks_seen(self, session: int) -> tuple[TaskSpec, ...]:
        return tuple(t for s in range(session + 1) for t in session_tasks(self.suite, s))

    def task_order(self) -> tuple[TaskSpec, ...]:
        """Every task in the order the sessions introduce them (the accuracy matrix's columns)."""
        return self.tasks_seen(self.num_sessions - 1)

    def session(self, index: int) -> Session:
        """Open session ``index``: earlier sessions are locked (their memory share kept first)."""
        if self.current is not None and index <= self.current:
            raise PartitionLockedError(f"session {index} was already opened; FSAIL moves forward "
                                       f"only (current session: {self.current})")
        for s in range(index):  # sessions skipped on resume are closed the same way
            self._close(s)
        tasks = session_tasks(self.suite, index)
        demos = session_demos(self.suite, index, self.shots, seed=self.seed, root=self.root)
        part = self.buffers.add_session(index, demos, {t.name: self.wording_ids(t) for t in tasks},
                                        generator=_generator(self.seed, index),
                                        keyframe_rules={t.name: t.keyframes for t in tasks})
        self.current = index
        if self.memory is not None:
            self.memory.reseed(_generator(self.seed, index, salt=7))
        seen = ()
        if self.access == "joint":
            seen = tuple(self.buffers.partition(s) for s in self.buffers.sessions)
        return Session(index, tuple(tasks), self.tasks_seen(index), part, self.memory, seen)

    def reseed(self, session: Session, salt: int) -> None:
        """Restart ``session``'s batch draws from a generator fixed by (seed, session, salt)."""
        session.partition.reseed(_generator(self.seed, session.index, salt))

    def __iter__(self) -> Iterator[Session]:
        return (self.session(t) for t in range(self.num_sessions))

    def _close(self, session: int) -> None:
        """Keep the memory's share of ``session`` (if declared), then lock it."""
        tasks = session_tasks(self.suite, session)
        if self.access == "joint":  # the oracle keeps every session, including skipped ones
            if session not in self.buffers.sessions:
                self.buffers.add_session(
                    session, session_demos(self.suite, session, self.shots, seed=self.seed, root=self.root),
                    {t.name: self.wording_ids(t) for t in tasks}, generator=_generator(self.seed, session),
                    keyframe_rules={t.name: t.keyframes for t in tasks})
            return
        if self.memory is not None and any(t.name not in self.memory.kept for t in tasks):
            # the same demos the session trained on, re-read from the cache (the stream is the
            # protocol's authority; the strategy never sees this read)
            demos = session_demos(self.suite, session, self.shots, seed=self.seed, root=self.root)
            gen = _generator(self.seed, session, salt=13)
            for task in tasks:
                n = int(demos[task.name]["episode"].max()) + 1
                keep = sorted(torch.randperm(n, generator=gen)[:self.memory.per_task].tolist())
                self.memory.add(task, session, demos[task.name], keep)
        if session in self.buffers.sessions and not self.buffers.locked(session):
            self.buffers.lock(session)

    def state_dict(self) -> dict:
        return {"current": self.current, "shots": self.shots, "seed": self.seed,
                "access": self.access,
                "memory": self.memory.state_dict() if self.memory is not None else None}
