from pathlib import Path

import pytest

from topic_rl.envs.suite import SuiteError, load_suite

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("name", ["mini", "mini_near", "fsail15"])
def test_shipped_suites_load(name):
    suite = load_suite(REPO / "envs" / f"{name}.yaml")
    assert suite.base_tasks and suite.incremental_tasks
    for task in suite.tasks:
        assert len(task.paraphrases) >= 3
        assert set(task.demo_seeds).isdisjoint(task.eval_seeds)
        assert suite.instructions[task.instruction_id] == task.instruction
        assert suite.task_of_instruction(task.paraphrase_ids[-1]) is task
    if name == "fsail15":
        assert (len(suite.base_tasks), len(suite.incremental_tasks)) == (10, 5)


def test_mini_near_shares_fsail15s_demos():
    from topic_rl.data.generate import demo_key

    near, full = (load_suite(REPO / "envs" / f"{n}.yaml") for n in ("mini_near", "fsail15"))
    for task in near.tasks:  # same task and demo settings: the same cache entries
        assert demo_key(task) == demo_key(full.task(task.name)), task.name


def test_with_base_tasks_keeps_the_first_k():
    suite = load_suite(REPO / "envs" / "mini_near.yaml")
    two = suite.with_base_tasks(2)
    assert [t.name for t in two.base_tasks] == [t.name for t in suite.base_tasks[:2]]
    assert two.incremental_tasks == suite.incremental_tasks and two.name == "mini_near-base2"
    assert two.instructions == suite.instructions  # indices line up with the full suite
    assert suite.with_base_tasks(len(suite.base_tasks)) is suite  # all of them: the suite itself
    with pytest.raises(ValueError, match="base_tasks=0"):
        suite.with_base_tasks(0)


def _write(tmp_path, text):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    return path


GOOD_TASK = """
  - name: PushCube
    env_id: PushCube-v1
    split: base
    instruction: push it
    paraphrases: [a, b, c]
"""
DEFAULTS = """
name: bad
defaults:
  obs_mode: state
  control_mode: pd_joint_pos
  max_episode_steps: 100
  num_demos: 10
  demo_seed: 0
  demo_seed_budget: 100
  eval_seed: 1000
  eval_episodes: 5
  eval_repeats: 2
tasks:
"""


def test_valid_minimal_suite(tmp_path):
    suite = load_suite(_write(tmp_path, DEFAULTS + GOOD_TASK))
    assert suite.task("PushCube").max_episode_steps == 100
    assert suite.instructions == ("push it", "a", "b", "c")


@pytest.mark.parametrize(
    "text, field, expected",
    [
        (DEFAULTS.replace("  max_episode_steps: 100\n", "") + GOOD_TASK,
         "tasks[0] (PushCube).max_episode_steps", "positive integer"),
        (DEFAULTS + GOOD_TASK.replace("split: base", "split: later"),
         "tasks[0] (PushCube).split", "one of ('base', 'incremental')"),
        (DEFAULTS + GOOD_TASK.replace("[a, b, c]", "[a, b]"),
         "tasks[0] (PushCube).paraphrases", "at least 3"),
        (DEFAULTS.replace("max_episode_steps: 100", "max_episode_steps: soon") + GOOD_TASK,
         "tasks[0] (PushCube).max_episode_steps", "positive integer"),
        (DEFAULTS.replace("eval_seed: 1000", "eval_seed: 50") + GOOD_TASK,
         "tasks[0] (PushCube).eval_seed", "disjoint from the demo seeds"),
        (DEFAULTS + GOOD_TASK + "    colour: red\n", "tasks[0] (PushCube).colour", "one of the task fields"),
        ("name: bad\ntasks: []\n", "tasks", "non-empty list"),
        (DEFAULTS + GOOD_TASK.replace("split: base", "split: incremental"), "tasks",
         "at least one task with split: base"),
    ],
)
def test_suite_errors_name_file_field_and_form(tmp_path, text, field, expected):
    path = _write(tmp_path, text)
    with pytest.raises(SuiteError) as err:
        load_suite(path)
    msg = str(err.value)
    assert msg.startswith(f"{path}: {field}: expected"), msg
    assert expected in msg


def test_incremental_pool_must_cover_shots(tmp_path):
    text = DEFAULTS + GOOD_TASK + GOOD_TASK.replace("PushCube", "PullCube").replace(
        "split: base", "split: incremental\n    num_demos: 3").replace("[a, b, c]", "[d, e, f]").replace(
        "push it", "pull it")
    with pytest.raises(SuiteError, match=r"num_demos: expected a shot pool of at least max\(shots\)=5"):
        load_suite(_write(tmp_path, text))


def test_missing_suite_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such suite file"):
        load_suite(tmp_path / "nope.yaml")


def test_malformed_yaml(tmp_path):
    with pytest.raises(SuiteError, match="expected valid YAML"):
        load_suite(_write(tmp_path, "name: [unclosed\n"))
