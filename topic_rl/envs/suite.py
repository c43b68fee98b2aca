"""FSAIL suites: the tasks, their instructions, split, demo counts and seeds, read from YAML.

A suite file (``envs/*.yaml``) has suite-wide ``defaults`` that each task may override, and a
list of ``tasks``, each ``split: base`` or ``split: incremental``. :func:`load_suite` validates
every field and fails with a :class:`SuiteError` that names the file, the field and the form
expected, so a typo never becomes a silently different benchmark.

Example:
    >>> from topic_rl.envs.suite import load_suite
    >>> suite = load_suite("envs/mini.yaml")
    >>> [t.name for t in suite.base_tasks]  # doctest: +SKIP
    ['PushCube', 'PickCube', 'StackCube']
    >>> suite.instructions[suite.task("PushCube").instruction_id]  # doctest: +SKIP
    'push the cube to the goal region'
"""

from __future__ import annotations

import difflib
import re
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import yaml

from topic_rl.envs.maniskill import OBS_MODES

SPLITS = ("base", "incremental")

# the fields a task must end up with (from its own entry or the suite's defaults)
_TASK_FIELDS = {
    "env_id": (str, "a ManiSkill environment id such as 'PickCube-v1'"),
    "split": (str, f"one of {SPLITS}"),
    "instruction": (str, "a non-empty instruction string"),
    "paraphrases": (list, "a list of at least 3 distinct instruction strings"),
    "control_mode": (str, "a ManiSkill controller name such as 'pd_ee_delta_pose'"),
    "obs_mode": (str, f"one of {OBS_MODES}"),
    "max_episode_steps": (int, "a positive integer (steps)"),
    "num_demos": (int, "a positive integer (base: demos per task; incremental: the shot pool)"),
    "demo_seed": (int, "a non-negative integer (first planner seed)"),
    "demo_seed_budget": (int, "a positive integer (planner seeds tried at most)"),
    "eval_seed": (int, "a non-negative integer (first evaluation seed)"),
    "eval_episodes": (int, "a positive integer"),
    "eval_repeats": (int, "a positive integer"),
}
_OPTIONAL_TASK_FIELDS = {"robot_uids": (str, "a ManiSkill robot id such as 'panda_stick'"),
                         "keyframes": (str, "a key-frame rule: 'peract' (default) or 'path_error'"),
                         "eval_paraphrases": (list, "a list of instruction strings used only at test time"),
                         "executor": (dict, "a mapping of key-pose executor fields "
                                            "(topic_rl.envs.keypose_env.ExecutorConfig), e.g. {max_step_m: 0.02}")}
KEYFRAME_RULES = ("peract", "path_error")
_SUITE_FIELDS = {"name", "description", "defaults", "tasks", "shots", "sim_backend", "action_dim"}


class SuiteError(ValueError):
    """A suite file with a missing or malformed field."""

    def __init__(self, path: str | Path, where: str, expected: str, got: Any = None):
        msg = f"{path}: {where}: expected {expected}"
        if got is not None:
            msg += f", got {got!r}"
        super().__init__(msg)


@dataclass(frozen=True)
class TaskSpec:
    """One task of a suite, fully resolved (defaults applied)."""

    name: str
    env_id: str
    split: str
    instruction: str
    paraphrases: tuple[str, ...]
    control_mode: str
    obs_mode: str
    max_episode_steps: int
    num_demos: int
    demo_seed: int
    demo_seed_budget: int
    eval_seed: int
    eval_episodes: int
    eval_repeats: int
    instruction_id: int = 0
    paraphrase_ids: tuple[int, ...] = ()
    # wordings never registered by a task lookup nor trained on (the lookup bench and
    # eval.instructions=paraphrase use them); their ids follow every task's instructions
    eval_paraphrases: tuple[str, ...] = ()
    eval_paraphrase_ids: tuple[int, ...] = ()
    robot_uids: str | None = None
    keyframes: str = "peract"  # how key frames are found in its demos (topic_rl.data.keyposes)
    # the key-pose executor's settings this task needs, over eval.executor's ((field, value), ...):
    # a strike must leave at the demo's speed (RollBall)
    executor: tuple[tuple[str, Any], ...] = ()

    @property
    def eval_seeds(self) -> range:
        """Evaluation seeds: ``eval_repeats`` blocks of ``eval_episodes`` seeds."""
        return range(self.eval_seed, self.eval_seed + self.eval_episodes * self.eval_repeats)

    @property
    def demo_seeds(self) -> range:
        """Seeds the planner may try, in order, until ``num_demos`` succeed."""
        return range(self.demo_seed, self.demo_seed + self.demo_seed_budget)

    def env_kwargs(self) -> dict:
        """Extra ``gym.make`` keyword arguments of this task (e.g. its robot)."""
        return {"robot_uids": self.robot_uids} if self.robot_uids else {}


@dataclass(frozen=True)
class Suite:
    """An FSAIL suite: base tasks (session 0) and incremental tasks (sessions 1..T, in order)."""

    name: str
    path: str
    tasks: tuple[TaskSpec, ...]
    instructions: tuple[str, ...]
    shots: tuple[int, ...] = (1, 5)
    sim_backend: str = "cpu"
    action_dim: int | None = None
    description: str = ""
    raw: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def base_tasks(self) -> tuple[TaskSpec, ...]:
        return tuple(t for t in self.tasks if t.split == "base")

    @property
    def incremental_tasks(self) -> tuple[TaskSpec, ...]:
        return tuple(t for t in self.tasks if t.split == "incremental")

    def task(self, name: str) -> TaskSpec:
        for t in self.tasks:
            if t.name == name or t.env_id == name:
                return t
        raise KeyError(f"{self.path}: no task {name!r}; tasks are {[t.name for t in self.tasks]}")

    def with_base_tasks(self, count: int) -> Suite:
        """The same suite with only its first ``count`` base tasks (the base-task ablation).

        Instruction indices are unchanged, so demos, policies and tables still line up. Every
        base task (``count == len(base_tasks)``) is the suite itself, so it shares its base
        session with runs that do not set the ablation.
        """
        base = self.base_tasks
        if not 0 < count <= len(base):
            raise ValueError(f"{self.path}: base_tasks={count} must be in [1, {len(base)}]")
        if count == len(base):
            return self
        keep = {t.name for t in base[:count]}
        tasks = tuple(t for t in self.tasks if t.split != "base" or t.name in keep)
        return replace(self, tasks=tasks, name=f"{self.name}-base{count}")

    def task_of_instruction(self, instruction_id: int) -> TaskSpec:
        """The task an instruction (main or paraphrase) belongs to."""
        for t in self.tasks:
            if instruction_id in (t.instruction_id, *t.paraphrase_ids, *t.eval_paraphrase_ids):
                return t
        raise KeyError(f"instruction id {instruction_id} is not in suite {self.name!r}")

    def to_dict(self) -> dict:
        return {"name": self.name, "path": self.path, "shots": list(self.shots),
                "tasks": [asdict(t) for t in self.tasks]}


def _check_type(path, where, value, typ, expected):
    if typ is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    else:
        ok = isinstance(value, typ)
    if not ok:
        raise SuiteError(path, where, expected, value)


def _executor_fields(path: Path, where: str, fields: dict) -> tuple[tuple[str, Any], ...]:
    """A task's executor settings, checked as ``ExecutorConfig`` checks them."""
    from topic_rl.envs.keypose_env import ExecutorConfig

    known = sorted(ExecutorConfig.__dataclass_fields__)
    for key in fields:
        if key not in known:
            raise SuiteError(path, f"{where}.{key}", f"one of the executor fields {known}", "an unknown field")
    try:
        ExecutorConfig(**fields)
    except (TypeError, ValueError) as err:
        raise SuiteError(path, where, "valid executor settings", str(err)) from None
    return tuple(sorted(fields.items()))


def _resolve_task(path: Path, i: int, entry: Any, defaults: dict) -> dict:
    where = f"tasks[{i}]"
    if not isinstance(entry, dict):
        raise SuiteError(path, where, "a mapping with at least 'name', 'env_id', 'split'", entry)
    name = entry.get("name")
    if not isinstance(name, str) or not name:
        raise SuiteError(path, f"{where}.name", "a non-empty task name", name)
    where = f"tasks[{i}] ({name})"
    known = set(_TASK_FIELDS) | set(_OPTIONAL_TASK_FIELDS) | {"name"}
    for key in entry:
        if key not in known:
            raise SuiteError(path, f"{where}.{key}", f"one of the task fields {sorted(known)}",
                             "an unknown field")
    task = {**defaults, **entry}
    for key, (typ, expected) in _TASK_FIELDS.items():
        if key not in task:
            raise SuiteError(path, f"{where}.{key}", f"{expected} (missing here and in defaults)")
        _check_type(path, f"{where}.{key}", task[key], typ, expected)
    for key, (typ, expected) in _OPTIONAL_TASK_FIELDS.items():
        if task.get(key) is not None:
            _check_type(path, f"{where}.{key}", task[key], typ, expected)
    if task.get("keyframes") is not None and task["keyframes"] not in KEYFRAME_RULES:
        raise SuiteError(path, f"{where}.keyframes", f"one of {KEYFRAME_RULES}", task["keyframes"])
    if task.get("keyframes") is None:
        task.pop("keyframes", None)
    task["executor"] = _executor_fields(path, f"{where}.executor", task.get("executor") or {})
    if not re.fullmatch(r"[A-Za-z0-9_]+-v\d+", task["env_id"]):
        raise SuiteError(path, f"{where}.env_id", "a ManiSkill environment id such as 'PickCube-v1'",
                         task["env_id"])
    if task["split"] not in SPLITS:
        raise SuiteError(path, f"{where}.split", f"one of {SPLITS}", task["split"])
    if task["obs_mode"] not in OBS_MODES:
        raise SuiteError(path, f"{where}.obs_mode", f"one of {OBS_MODES}", task["obs_mode"])
    if not task["instruction"].strip():
        raise SuiteError(path, f"{where}.instruction", "a non-empty instruction string", "")
    para = task["paraphrases"]
    if len(para) < 3 or not all(isinstance(p, str) and p.strip() for p in para) \
            or len(set(para) | {task["instruction"]}) != len(para) + 1:
        raise SuiteError(path, f"{where}.paraphrases",
                         "at least 3 distinct non-empty strings, none equal to the instruction", para)
    held_out = task.get("eval_paraphrases")
    if held_out is not None and (not held_out or not all(isinstance(p, str) and p.strip() for p in held_out)
                                 or len(set(held_out) | set(para) | {task["instruction"]})
                                 != len(held_out) + len(para) + 1):
        raise SuiteError(path, f"{where}.eval_paraphrases", "distinct non-empty strings, none equal to "
                         "the instruction or one of its paraphrases", held_out)
    for key in ("max_episode_steps", "num_demos", "demo_seed_budget", "eval_episodes", "eval_repeats"):
        if task[key] <= 0:
            raise SuiteError(path, f"{where}.{key}", "a positive integer", task[key])
    for key in ("demo_seed", "eval_seed"):
        if task[key] < 0:
            raise SuiteError(path, f"{where}.{key}", "a non-negative integer", task[key])
    if task["demo_seed_budget"] < task["num_demos"]:
        raise SuiteError(path, f"{where}.demo_seed_budget", f"at least num_demos={task['num_demos']}",
                         task["demo_seed_budget"])
    demo = range(task["demo_seed"], task["demo_seed"] + task["demo_seed_budget"])
    ev = range(task["eval_seed"], task["eval_seed"] + task["eval_episodes"] * task["eval_repeats"])
    if demo.start < ev.stop and ev.start < demo.stop:
        raise SuiteError(path, f"{where}.eval_seed",
                         f"evaluation seeds disjoint from the demo seeds [{demo.start}, {demo.stop})",
                         f"[{ev.start}, {ev.stop})")
    return task


def registered_env_ids() -> set[str]:
    """Every env id ManiSkill's registry knows, the project's own tasks included."""
    import mani_skill.envs  # noqa: F401  (registers ManiSkill's tasks)
    from mani_skill.utils.registration import REGISTERED_ENVS

    import topic_rl.envs.tasks  # noqa: F401  (registers the project's own tasks)

    return set(REGISTERED_ENVS)


def check_env_id(path: str | Path, where: str, env_id: str) -> None:
    """A :class:`SuiteError` naming ``env_id`` and the nearest registered ids if ManiSkill has no
    such env (a typo would otherwise surface much later, as a planner that finds no solution)."""
    known = registered_env_ids()
    if env_id in known:
        return
    near = difflib.get_close_matches(env_id, sorted(known), n=3, cutoff=0.6)
    hint = f"did you mean {' or '.join(repr(n) for n in near)}?" if near else \
        f"none is close; {len(known)} ids are registered (mani_skill.utils.registration.REGISTERED_ENVS)"
    raise SuiteError(path, where, f"an env id registered with ManiSkill ({hint})", env_id)


def load_suite(path: str | Path) -> Suite:
    """Read and validate a suite YAML file (see ``envs/fsail15.yaml`` for the format)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such suite file; suites live in envs/ (e.g. envs/mini.yaml)")
    try:
        raw = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        raise SuiteError(path, "YAML", "valid YAML", str(err).splitlines()[0]) from None
    if not isinstance(raw, dict):
        raise SuiteError(path, "top level", "a mapping with 'name', 'defaults' and 'tasks'", raw)
    for key in raw:
        if key not in _SUITE_FIELDS:
            raise SuiteError(path, key, f"one of the suite fields {sorted(_SUITE_FIELDS)}", "an unknown field")
    name = raw.get("name")
    if not isinstance(name, str) or not name:
        raise SuiteError(path, "name", "a non-empty suite name", name)
    defaults = raw.get("defaults", {}) or {}
    if not isinstance(defaults, dict):
        raise SuiteError(path, "defaults", "a mapping of task fields", defaults)
    for key in defaults:
        if key not in _TASK_FIELDS and key not in _OPTIONAL_TASK_FIELDS:
            raise SuiteError(path, f"defaults.{key}", f"one of the task fields {sorted(_TASK_FIELDS)}",
                             "an unknown field")
    entries = raw.get("tasks")
    if not isinstance(entries, list) or not entries:
        raise SuiteError(path, "tasks", "a non-empty list of tasks", entries)
    shots = raw.get("shots", [1, 5])
    if not isinstance(shots, list) or not shots or not all(
            isinstance(s, int) and not isinstance(s, bool) and s > 0 for s in shots):
        raise SuiteError(path, "shots", "a list of positive integers such as [1, 5]", shots)

    resolved = [_resolve_task(path, i, e, defaults) for i, e in enumerate(entries)]
    names = [t["name"] for t in resolved]
    if len(set(names)) != len(names):
        raise SuiteError(path, "tasks", "unique task names", names)
    if not any(t["split"] == "base" for t in resolved):
        raise SuiteError(path, "tasks", "at least one task with split: base")
    for t in resolved:
        if t["split"] == "incremental" and t["num_demos"] < max(shots):
            raise SuiteError(path, f"tasks ({t['name']}).num_demos",
                             f"a shot pool of at least max(shots)={max(shots)}", t["num_demos"])
    for key in ("control_mode", "obs_mode"):
        values = {t[key] for t in resolved}
        if len(values) != 1:
            raise SuiteError(path, key, "one value shared by every task (one observation and "
                             "action space for the whole suite)", sorted(values))
    action_dim = raw.get("action_dim")
    if action_dim is not None and (not isinstance(action_dim, int) or action_dim <= 0):
        raise SuiteError(path, "action_dim", "a positive integer (the shared action width)", action_dim)
    backend = raw.get("sim_backend", "cpu")
    if backend not in ("cpu", "gpu", "auto"):
        raise SuiteError(path, "sim_backend", "'cpu', 'gpu' or 'auto'", backend)

    for i, t in enumerate(resolved):
        check_env_id(path, f"tasks[{i}] ({t['name']}).env_id", t["env_id"])
    instructions: list[str] = []
    specs = []
    for t in resolved:
        iid = len(instructions)
        instructions.append(t["instruction"])
        pids = tuple(range(len(instructions), len(instructions) + len(t["paraphrases"])))
        instructions.extend(t["paraphrases"])
        specs.append((t, iid, pids))
    tasks = []
    for t, iid, pids in specs:  # held-out wordings last: the training instructions' ids stay put
        held_out = tuple(t.get("eval_paraphrases") or ())
        eids = tuple(range(len(instructions), len(instructions) + len(held_out)))
        instructions.extend(held_out)
        tasks.append(TaskSpec(**{**t, "paraphrases": tuple(t["paraphrases"]), "eval_paraphrases": held_out},
                              instruction_id=iid, paraphrase_ids=pids, eval_paraphrase_ids=eids))
    if len(set(instructions)) != len(instructions):
        dup = sorted({s for s in instructions if instructions.count(s) > 1})
        raise SuiteError(path, "instructions", "instructions unique across tasks", dup)
    return Suite(name=name, path=str(path), tasks=tuple(tasks), instructions=tuple(instructions),
                 shots=tuple(shots), sim_backend=backend, action_dim=action_dim, description=raw.get("description", ""),
                 raw=raw)
