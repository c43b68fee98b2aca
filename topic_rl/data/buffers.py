"""Session-partitioned replay buffers for FSAIL, sampling action chunks.

- :func:`add_action_chunks` gives every transition ``action_chunk`` (its next H actions,
  ``[H, A]``) and ``action_is_pad`` (``[H]``, True past the episode end, where the episode's
  last action is repeated), the convention of torchrl's ``BCLoss(pad_mask=...)``.
- :class:`TaskReplayBuffer` is a TorchRL ``TensorDictReplayBuffer`` over one task's demos.
- :class:`SessionPartition` holds the task buffers of one FSAIL session and samples batches
  balanced over its tasks. Tasks may have different observation entries (each ManiSkill task
  has its own state dict), so a batch is a lazy stack ``[num_tasks, per_task]``: dense where
  the tasks agree, per-task (``batch.tensordicts[i]``) where they do not.
- :class:`SessionReplayBuffers` is one partition per session. ``lock(s)`` drops partition
  ``s``'s data and makes every later read of it raise :class:`PartitionLockedError`: the FSAIL
  rule that an earlier session's data is gone.

Example:
    >>> from topic_rl.data.buffers import SessionReplayBuffers
    >>> buffers = SessionReplayBuffers(horizon=8)
    >>> buffers.add_session(0, {"PushCube": push_td, "PickCube": pick_td},
    ...                     {"PushCube": 0, "PickCube": 4})  # doctest: +SKIP
    >>> batch = buffers.sample(0, 256)  # doctest: +SKIP
    >>> batch["action_chunk"].shape  # doctest: +SKIP
    torch.Size([2, 128, 8, 7])
    >>> buffers.lock(0)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import torch
import torch.nn.functional as F
from tensordict import LazyStackedTensorDict, TensorDict, TensorDictBase
from torchrl.data import RandomSampler, TensorDictReplayBuffer, TensorStorage

from topic_rl.data.keyposes import KeyframeConfig, add_keypose_targets
from topic_rl.data.store import episode_bounds

TARGET_KINDS = ("keypose", "dense")


@dataclass(frozen=True)
class ActionTargets:
    """What every sampled transition is paired with, as ``action_chunk`` / ``action_is_pad``.

    ``kind="dense"``: its next ``horizon`` control actions (:func:`add_action_chunks`);
    ``"keypose"``: its next ``horizon`` key poses (:func:`~topic_rl.data.keyposes.add_keypose_targets`),
    key frames found by ``keyframes`` (a task's own rule, e.g. ``path_error`` for drawing,
    replaces ``keyframes.rule``), kept only at the observations a key-pose policy is queried
    from (``samples="arrivals"`` of :func:`~topic_rl.data.keyposes.add_keypose_targets`:
    training on every step measured 0.30 against 0.90, docs/experiments/2026-12-18-superseded.md).
    """

    kind: str = "dense"
    horizon: int = 8
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)

    def __post_init__(self):
        if self.kind not in TARGET_KINDS:
            raise ValueError(f"action targets must be one of {TARGET_KINDS}, got {self.kind!r}")
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")

    def add(self, td: TensorDictBase, action_dim: int | None = None, rule: str | None = None) -> TensorDictBase:
        """``td`` (one task's demo transitions) with its targets added."""
        if self.kind == "dense":
            return add_action_chunks(td, self.horizon, action_dim)
        cfg = self.keyframes if rule is None else replace(self.keyframes, rule=rule)
        # key frames read the gripper from the task's own action width (a padded zero is not
        # a gripper command), so the padding to the suite's width comes after them
        td = add_keypose_targets(td, self.horizon, cfg, samples="arrivals")
        if action_dim is not None and td["action"].shape[-1] < action_dim:
            td["action"] = F.pad(td["action"], (0, action_dim - td["action"].shape[-1]))
        return td


def as_targets(horizon: int | ActionTargets) -> ActionTargets:
    """An :class:`ActionTargets` from one, or from a dense chunk length."""
    return horizon if isinstance(horizon, ActionTargets) else ActionTargets("dense", int(horizon))


class PartitionLockedError(PermissionError):
    """Read of a session partition whose data the FSAIL protocol has made unavailable."""


def add_action_chunks(td: TensorDictBase, horizon: int, action_dim: int | None = None) -> TensorDictBase:
    """Add ``action_chunk`` ``[N, H, A]`` and ``action_is_pad`` ``[N, H]`` to demo transitions.

    ``action_dim`` zero-pads actions to the suite's shared action width.
    """
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    action = td["action"]
    if action_dim is not None and action.shape[-1] < action_dim:
        action = F.pad(action, (0, action_dim - action.shape[-1]))
        td["action"] = action
    starts, lengths = episode_bounds(td)
    n = td.batch_size[0]
    ends = torch.repeat_interleave(starts + lengths - 1, lengths)  # last index of each episode
    idx = torch.arange(n).unsqueeze(1) + torch.arange(horizon).unsqueeze(0)  # [N, H]
    pad = idx > ends.unsqueeze(1)
    idx = torch.minimum(idx, ends.unsqueeze(1))
    td["action_chunk"] = action[idx]
    td["action_is_pad"] = pad
    return td


class TaskReplayBuffer(TensorDictReplayBuffer):
    """One task's demo transitions (with action chunks) in a TorchRL replay buffer.

    Observations stay where they are (memory-mapped demos are not read into memory); only
    the action chunks, ``H`` times the actions, are built in memory. ``instruction`` is the
    task's instruction index, or several (its wordings): each sampled transition then gets
    one of them, drawn with the buffer's generator (stored transitions keep the first).
    """

    def __init__(self, demos: TensorDictBase, *, horizon: int | ActionTargets, instruction: int | Sequence[int],
                 action_dim: int | None = None, name: str = "", generator=None,
                 keyframe_rule: str | None = None):
        # a shallow copy: the new entries must not be written into the cached demos
        td = TensorDict({k: demos.get(k) for k in demos.keys()}, batch_size=demos.batch_size)
        td = as_targets(horizon).add(td, action_dim, keyframe_rule)
        self.instructions = torch.as_tensor([instruction] if isinstance(instruction, int) else list(instruction),
                                            dtype=torch.int64)
        if not len(self.instructions):
            raise ValueError(f"task {name!r}: no instruction index")
        td["instruction"] = torch.full(td.batch_size, int(self.instructions[0]), dtype=torch.int64)
        super().__init__(storage=TensorStorage(td), sampler=RandomSampler(), generator=generator)
        self._wording_generator = generator
        self.name = name
        self.num_episodes = int(td["episode"].max()) + 1 if len(td) else 0
        self._locked_in_session: int | None = None

    def lock(self, session: int) -> None:
        """Drop the data; every later read raises :class:`PartitionLockedError`."""
        self.empty()
        self._locked_in_session = session

    def _check(self) -> None:
        if self._locked_in_session is not None:
            raise PartitionLockedError(
                f"task {self.name!r} of session {self._locked_in_session}: its demos are no "
                "longer accessible (FSAIL: data of an earlier session is gone)"
            )

    def episode_seeds(self) -> list[int]:
        """The environment seeds of this task's demos (each demo's initial state), ascending."""
        return sorted(set(self[:]["seed"].tolist()))

    def sample(self, *args, **kwargs):
        self._check()
        batch = super().sample(*args, **kwargs)
        if len(self.instructions) > 1:  # one of the task's wordings per sample
            pick = torch.randint(len(self.instructions), batch.batch_size, generator=self._wording_generator)
            batch.set("instruction", self.instructions[pick])
        return batch

    def __getitem__(self, index):
        self._check()
        return super().__getitem__(index)

    def __len__(self) -> int:
        self._check()
        return super().__len__()


class SessionPartition:
    """The demos of one FSAIL session: one :class:`TaskReplayBuffer` per task."""

    def __init__(self, session: int, tasks: dict[str, TaskReplayBuffer],
                 generator: torch.Generator | None = None):
        if not tasks:
            raise ValueError(f"session {session}: a partition needs at least one task")
        self.session = session
        self._tasks: dict[str, TaskReplayBuffer] | None = dict(tasks)
        self.task_names = tuple(tasks)
        self.generator = generator  # the one its task buffers draw from, if it was given it

    def reseed(self, generator: torch.Generator) -> None:
        """Draw the next batches as ``generator`` would (its state is copied in)."""
        if self.generator is None:
            raise ValueError(f"session {self.session}'s partition was built without a generator "
                             "(SessionReplayBuffers.add_session gives it one)")
        self.generator.set_state(generator.get_state())

    @property
    def locked(self) -> bool:
        return self._tasks is None

    def _check(self) -> dict[str, TaskReplayBuffer]:
        if self._tasks is None:
            raise PartitionLockedError(
                f"session {self.session}'s demos are no longer accessible (FSAIL: data of an "
                "earlier session is gone; only a declared replay memory may keep some)"
            )
        return self._tasks

    def task_buffer(self, name: str) -> TaskReplayBuffer:
        return self._check()[name]

    def __len__(self) -> int:
        return sum(len(b) for b in self._check().values())

    def num_episodes(self) -> dict[str, int]:
        return {k: b.num_episodes for k, b in self._check().items()}

    def sample(self, batch_size: int) -> LazyStackedTensorDict:
        """A task-balanced batch ``[num_tasks, batch_size // num_tasks]``.

        Every task contributes the same number of samples, so a ``batch_size`` that is not a
        multiple of the number of tasks is rounded down to one.
        """
        tasks = self._check()
        if batch_size < len(tasks):
            raise ValueError(f"batch_size={batch_size} is smaller than the session's "
                             f"{len(tasks)} tasks; use at least one sample per task")
        per_task = batch_size // len(tasks)
        parts = [b.sample(per_task) for b in tasks.values()]
        for part in parts:
            part.pop("index", None)
        return LazyStackedTensorDict.lazy_stack(parts, dim=0)

    def lock(self) -> None:
        for buffer in self._check().values():
            buffer.lock(self.session)  # also stops reads through references held elsewhere
        self._tasks = None


class SessionReplayBuffers:
    """One replay partition per FSAIL session, with the access rule enforced.

    Args:
        horizon: action-chunk length H, or the :class:`ActionTargets` (key poses or chunks).
        action_dim: the suite's shared action width (actions are zero-padded to it).
        seed: seeds the buffers' sampling generator (reproducible batches).
    """

    def __init__(self, horizon: int | ActionTargets = 8, action_dim: int | None = None,
                 seed: int | None = None):
        self.horizon = as_targets(horizon)
        self.action_dim = action_dim
        self._generator = torch.Generator()
        if seed is not None:
            self._generator.manual_seed(seed)
        self._partitions: dict[int, SessionPartition] = {}

    def add_session(self, session: int, demos: dict[str, TensorDictBase],
                    instructions: dict[str, int | Sequence[int]], generator: torch.Generator | None = None,
                    keyframe_rules: dict[str, str] | None = None) -> SessionPartition:
        """Make session ``session``'s partition from ``{task name: demo TensorDict}``.

        ``instructions`` maps each task to its instruction index in the suite's table (or to
        several: its wordings, one drawn per sample);
        ``generator`` (default: the shared one) draws this partition's batches;
        ``keyframe_rules`` a task's own key-frame rule (key-pose targets).
        """
        if session in self._partitions:
            raise ValueError(f"session {session} already has a partition")
        missing = sorted(set(demos) - set(instructions))
        if missing:
            raise KeyError(f"session {session}: no instruction index for task(s) {missing}")
        generator = generator or self._generator
        tasks = {
            name: TaskReplayBuffer(td, horizon=self.horizon, instruction=instructions[name],
                                   action_dim=self.action_dim, name=name, generator=generator,
                                   keyframe_rule=(keyframe_rules or {}).get(name))
            for name, td in demos.items()
        }
        part = SessionPartition(session, tasks, generator)
        self._partitions[session] = part
        return part

    def partition(self, session: int) -> SessionPartition:
        if session not in self._partitions:
            raise KeyError(f"no partition for session {session}; sessions: {sorted(self._partitions)}")
        return self._partitions[session]

    def sample(self, session: int, batch_size: int) -> LazyStackedTensorDict:
        return self.partition(session).sample(batch_size)

    def lock(self, session: int) -> None:
        """Make session ``session``'s data unreadable from now on."""
        self.partition(session).lock()

    def locked(self, session: int) -> bool:
        return self.partition(session).locked

    @property
    def sessions(self) -> list[int]:
        return sorted(self._partitions)


def select_episodes(td: TensorDictBase, episodes: list[int]) -> TensorDictBase:
    """The transitions of the given episodes, renumbered 0..len(episodes)-1 in that order."""
    parts = []
    for new, ep in enumerate(episodes):
        part = td[td["episode"] == ep]
        if not len(part):
            raise IndexError(f"episode {ep} not in these demos ({int(td['episode'].max()) + 1} episodes)")
        part = part.clone()
        part["episode"] = torch.full_like(part["episode"], new)
        parts.append(part)
    return torch.cat(parts)


def draw_shots(pool_size: int, shots: int, seed: int, session: int) -> list[int]:
    """Which episodes of an incremental task's fixed pool a ``shots``-shot session uses."""
    if not 0 < shots <= pool_size:
        raise ValueError(f"shots={shots} must be in [1, pool size {pool_size}]")
    gen = torch.Generator().manual_seed(int(seed) * 1000 + int(session))
    return sorted(torch.randperm(pool_size, generator=gen)[:shots].tolist())


def session_tasks(suite, session: int) -> list:
    """The suite tasks session ``session`` introduces: all base tasks for 0, else one new task."""
    if session == 0:
        return list(suite.base_tasks)
    if not 0 < session <= len(suite.incremental_tasks):
        raise IndexError(f"{suite.path}: session {session} does not exist (sessions 0.."
                         f"{len(suite.incremental_tasks)})")
    return [suite.incremental_tasks[session - 1]]


def session_demos(suite, session: int, shots: int, *, seed: int = 0, root=None
                  ) -> dict[str, TensorDictBase]:
    """``{task name: demos}`` of one session: full demos in session 0, ``shots`` drawn ones later.

    Demos come from the cache (``tools/make_demos.py``); missing ones raise
    :class:`~topic_rl.data.store.DemoCacheError` with the command that makes them.
    """
    from topic_rl.data.generate import demo_entry
    from topic_rl.data.store import load_demos

    hint = f"run `python tools/make_demos.py --suite {suite.path}` first"
    out = {}
    for task in session_tasks(suite, session):
        demos = load_demos(demo_entry(task, root), regenerate_hint=hint)
        if session > 0:
            demos = select_episodes(demos, draw_shots(task.num_demos, shots, seed, session))
        out[task.name] = demos
    return out


WORDINGS = ("instruction", "paraphrases")


def wording_ids(task, wordings: str = "instruction") -> int | tuple[int, ...]:
    """The instruction index(es) a task's samples are worded with: its instruction, or
    (``"paraphrases"``) its instruction and its suite paraphrases, never its held-out
    ``eval_paraphrases``."""
    if wordings not in WORDINGS:
        raise ValueError(f"wordings must be one of {WORDINGS}, got {wordings!r}")
    return task.instruction_id if wordings == "instruction" else (task.instruction_id, *task.paraphrase_ids)


def build_session_buffers(suite, shots: int, *, horizon: int | ActionTargets = 8, seed: int = 0,
                          root=None, wordings: str = "instruction") -> SessionReplayBuffers:
    """Every session's partition at once (session 0 = base tasks, t = incremental task t),
    each task's samples worded as :func:`wording_ids` says.

    For the FSAIL protocol itself use :class:`topic_rl.fsail.FSAILStream`, which builds one
    session at a time and locks the earlier ones.
    """
    buffers = SessionReplayBuffers(horizon=horizon, action_dim=suite.action_dim, seed=seed)
    for s in range(len(suite.incremental_tasks) + 1):
        tasks = session_tasks(suite, s)
        buffers.add_session(s, session_demos(suite, s, shots, seed=seed, root=root),
                            {t.name: wording_ids(t, wordings) for t in tasks},
                            keyframe_rules={t.name: t.keyframes for t in tasks})
    return buffers
